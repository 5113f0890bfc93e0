"""The picture of ``nacmosaic explain``: working image A with the query point, then one heat map per
row (attention of each cross layer, confidence) over working image B, as a small multiple.

Coordinates: points are (x, y) working-image pixels, (0, 0) the centre of the top-left pixel; a
coarse cell (c, r) is centred on pixel ``stride * (c, r)`` and drawn as the ``stride`` px square
around it.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from nacbase.atomic import atomic_output

#: resolution of the figure (dots per inch), as the eval report's figures
FIGURE_DPI = 110
#: gamma of the heat maps' colour scale: a confident row is one hot cell among thousands near zero,
#: and a square-root scale keeps its neighbourhood visible (the colour bar still reads in the
#: map's own units)
HEAT_GAMMA = 0.5
#: height of one panel's image in inches; its width follows the working image's aspect
PANEL_HEIGHT_INCHES = 4.6
#: inches a panel adds to its image's width for the colour bar and margins
PANEL_MARGIN_INCHES = 1.0
#: narrowest and widest panel in inches: a strip-shaped frame still gets a readable panel
PANEL_WIDTH_RANGE = (2.6, 7.5)
#: inches above each panel for its (up to three-line) title
PANEL_TITLE_INCHES = 0.6
#: inches per line of the figure's caption
CAPTION_LINE_INCHES = 0.2
#: widest figure in inches (about 1800 px at FIGURE_DPI): panels wrap into rows beyond it
MAX_FIGURE_INCHES = 16.5


def panel_width(shape: tuple[int, int]) -> float:
    """Width in inches of a panel showing an image of ``shape`` (rows, cols) at the panel height."""
    width = PANEL_HEIGHT_INCHES * shape[1] / max(shape[0], 1) + PANEL_MARGIN_INCHES
    return float(np.clip(width, *PANEL_WIDTH_RANGE))


def panel_layout(panels: int, width: float) -> tuple[int, int]:
    """``(rows, columns)`` of the small multiple of ``panels`` panels ``width`` inches wide: as
    many per row as :data:`MAX_FIGURE_INCHES` allows, then the fewest columns that fill the rows
    (landscape frames: 4 panels -> 2 x 2; portrait strips: 4 -> 1 x 4)."""
    per_row = max(1, min(panels, int(MAX_FIGURE_INCHES // width)))
    rows = math.ceil(panels / per_row)
    return rows, math.ceil(panels / rows)


def _heat_panel(ax, fig, image1: np.ndarray, title: str, heat: np.ndarray, stride: int, top: int) -> None:
    """One heat map ``heat`` (rows, cols of B's cells) over working image B, its ``top`` strongest
    cells circled and the strongest starred."""
    from matplotlib.colors import PowerNorm

    h1, w1 = image1.shape
    ax.imshow(image1, cmap="gray")
    # a cell centred on pixel stride*c covers [stride*c - stride/2, stride*c + stride/2]
    ext = (-stride / 2, heat.shape[1] * stride - stride / 2, heat.shape[0] * stride - stride / 2, -stride / 2)
    finite = heat[np.isfinite(heat)]
    vmax = float(finite.max()) if finite.size and finite.max() > 0 else 1.0
    im = ax.imshow(heat, cmap="jet", alpha=0.5, extent=ext, interpolation="nearest",
                   norm=PowerNorm(HEAT_GAMMA, vmin=0.0, vmax=vmax))
    flat = np.where(np.isfinite(heat), heat, -np.inf).ravel()
    best = np.argsort(flat)[::-1][:top]
    ys, xs = np.divmod(best, heat.shape[1])
    ax.scatter(xs * stride, ys * stride, s=14, facecolors="none", edgecolors="white", linewidths=0.8)
    ax.scatter(xs[:1] * stride, ys[:1] * stride, s=160, marker="*", facecolors="yellow", edgecolors="black",
               linewidths=0.8)
    ax.set_xlim(-0.5, w1 - 0.5)
    ax.set_ylim(h1 - 0.5, -0.5)
    ax.set_title(f"B: {title}\ntop {len(best)} circled, peak {flat[best[0]]:.3g} starred", fontsize=8)
    fig.colorbar(im, ax=ax, fraction=0.035)


def draw_explain(out: Path, image0: np.ndarray, image1: np.ndarray, query_xy, maps: list[tuple[str, np.ndarray]],
                 grid: tuple[int, int], stride: int, extent1: tuple[int, int], top: int, caption: str) -> None:
    """Write the PNG ``out``: working image A with the query point (x, y working px), then one panel
    per map (``(title, (L,) values)`` over the ``grid`` of B's cells, cut to ``extent1`` rows and
    columns) over working image B; ``caption`` (may hold newlines) above them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    width = panel_width(image1.shape)
    rows, cols = panel_layout(1 + len(maps), width)
    caption_inches = CAPTION_LINE_INCHES * (caption.count("\n") + 1) + CAPTION_LINE_INCHES / 2
    height = (PANEL_HEIGHT_INCHES + PANEL_TITLE_INCHES) * rows + caption_inches
    fig, axes = plt.subplots(rows, cols, figsize=(width * cols, height), squeeze=False)
    axes = axes.ravel()
    axes[0].imshow(image0, cmap="gray")
    axes[0].scatter([query_xy[0]], [query_xy[1]], s=120, marker="+", c="red", linewidths=2)
    axes[0].set_title("A: query point", fontsize=8)
    for ax, (title, values) in zip(axes[1:], maps):
        _heat_panel(ax, fig, image1, title, values.reshape(grid)[: extent1[0], : extent1[1]], stride, top)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    for ax in axes[1 + len(maps):]:
        ax.axis("off")
    fig.suptitle(caption, fontsize=9)
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 1.0 - caption_inches / height))  # the caption keeps its own band
    with atomic_output(out, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=FIGURE_DPI, format="png")
    plt.close(fig)
