"""A tiny ortho pair dataset with known per-match errors, and the matcher that returns them: shared
by the eval tests (the ``tiny_dataset`` fixture in conftest.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nacmosaic.match.base import Matches
from synth.array_files import write_png
from synth.dataset_manifest import MANIFEST, append_manifest, make_meta, write_meta

H, W = 64, 80


# Per pair: sun angles, ground-truth offset, and the errors (dx, dy) a fixture matcher adds to the
# ground truth of its points; "outside" points of image0 have no ground truth (they leave image1).
PAIRS = [
    # azimuth diff 180, elevation diff 0: 4 errors of 0.5 px, 4 of 3 px, 2 of 10 px
    dict(sun0=(0, 2), sun1=(180, 2), offset=(5, -3), errors=[(0.5, 0)] * 4 + [(3, 0)] * 4 + [(6, 8)] * 2, outside=0),
    # azimuth diff 90: 10 errors of 0.2 px and 2 points without ground truth
    dict(sun0=(30, 3), sun1=(120, 3), offset=(-4, 2), errors=[(0.2, 0)] * 10, outside=2),
    # azimuth diff 180 (wrapped: 350 vs 170), elevation diff 0.4 -> same 1-deg cell as pair 0
    dict(sun0=(350, 1.6), sun1=(170, 2.0), offset=(2, 2), errors=[(0, 3)] * 5, outside=0),
]


def write_tiny_dataset(root: Path) -> Path:
    """An ortho pair dataset in the synth layout: uint8 PNGs, shadow masks, manifest with offsets."""
    rng = np.random.default_rng(1)
    meta = make_meta("ortho", {"window": [W, H]}, 0, {"test": True})
    root.mkdir(parents=True)
    write_meta(root, meta, {})
    entries = []
    for k, p in enumerate(PAIRS):
        files = {f"image{s}": f"images/{k:06d}_{s}.png" for s in (0, 1)}
        files.update({f"shadow{s}": f"masks/{k:06d}_{s}.png" for s in (0, 1)})
        for s in (0, 1):
            write_png(root / files[f"image{s}"], rng.integers(0, 255, (H, W), dtype=np.uint8))
            write_png(root / files[f"shadow{s}"], np.zeros((H, W), bool))
        entries.append({"index": k, **files, "offset": list(p["offset"]),
                        "sun0": {"azimuth_deg": p["sun0"][0], "elevation_deg": p["sun0"][1]},
                        "sun1": {"azimuth_deg": p["sun1"][0], "elevation_deg": p["sun1"][1]},
                        "correspondences": []})
    append_manifest(root / MANIFEST, entries)
    return root


def fixture_confidence(pair: dict) -> np.ndarray:
    """Confidence the fixture gives each match: 0.9 under 1 px, 0.6 under 5 px, 0.35 beyond, and 0.6
    for the points without ground truth (listed last)."""
    size = np.linalg.norm(np.asarray(pair["errors"], float), axis=1)
    conf = np.where(size < 1, 0.9, np.where(size < 5, 0.6, 0.35))
    return np.concatenate([conf, np.full(pair["outside"], 0.6)])


class FixedErrorMatcher:
    """Test fixture: returns ground truth plus the listed errors for the pair it recognises."""

    name = "fixed-error"

    def __init__(self, root: Path, **_):
        from synth.dataset import load_dataset

        ds = load_dataset(root)
        self.by_image = {ds[k].image0.tobytes(): k for k in range(len(ds))}

    def match(self, image0, image1, mask0=None, mask1=None) -> Matches:
        p = PAIRS[self.by_image[np.asarray(image0).tobytes()]]
        n = len(p["errors"])
        pts0 = np.stack([np.linspace(20, 50, n), np.full(n, 30.0)], axis=1)
        pts1 = pts0 + np.asarray(p["offset"], float) + np.asarray(p["errors"], float)
        if p["outside"]:
            # image0 points whose image lies beyond image1's right edge: no ground truth
            out0 = np.stack([np.full(p["outside"], W - 1.0 - p["offset"][0] + 3.0), np.full(p["outside"], 10.0)], 1)
            pts0, pts1 = np.vstack([pts0, out0]), np.vstack([pts1, out0 + [p["offset"][0], p["offset"][1]]])
        return Matches(pts0, pts1, fixture_confidence(p))
