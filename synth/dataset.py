"""Pair datasets on disk: manifest I/O, resumable writing helpers, loaders and ground-truth mapping.

Layout of one dataset directory (one "set")::

    meta.json         {"format": "nacmosaic-pairs", "version", "kind", "config", "seed", "source",
                       "counts"}; identity = everything but "counts"
    manifest.jsonl    one JSON object per pair, sorted by "index" once a run completes
    images/, masks/   ortho pairs: uint8 PNG windows and their shadow masks (0 / 255)
    cams/NNNNN/       perspective pairs: cam0 frame, cam1 frames, masks, depth0.npy, depth1.npy

Conventions (docs/conventions.md): image points are (x, y) pixels with (0, 0) the centre of the
top-left pixel; correspondences are rows ``(x0, y0, x1, y1)``; sun angles in degrees.

Ground truth:

* **ortho** -- ``entry["offset"] = (dx, dy)``: point ``(x, y)`` of image0 is ``(x + dx, y + dy)``
  in image1 (both windows of maps rendered on the same grid, so the offset is a whole number of
  pixels).
* **perspective** -- per camera ``K`` (3x3, pixel-centre origin), ``R`` (3x3, world -> camera) and
  ``position`` (metres, world X east, Y north, Z up); a camera point is ``R @ (X - position)``, its
  +z the viewing direction, and depth files hold that camera-z depth in metres (NaN = no terrain).

Writing: image files are written atomically first and the manifest line is appended last, so an
interrupted run leaves only complete entries (plus at most a truncated final line, dropped when
read). A rerun with the same identity resumes; a different identity is refused before any write.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import cv2
import numpy as np

from nacbase.atomic import atomic_output
from nacbase.errors import DatasetError, NacMosaicError, OutputError
from synth.render import Sun

FORMAT = "nacmosaic-pairs"
FORMAT_VERSION = 1
MANIFEST = "manifest.jsonl"
META = "meta.json"
KINDS = ("ortho", "perspective")

# Identity keys of meta.json: a rerun must match all of them to resume.
_IDENTITY_KEYS = ("format", "version", "kind", "config", "seed", "source")


# ---------------------------------------------------------------------------------------------
# small file helpers


def json_line(entry: dict) -> str:
    """One manifest line: compact, key-sorted JSON (deterministic bytes)."""
    return json.dumps(entry, sort_keys=True, separators=(",", ":"), allow_nan=False)


def write_png(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write a uint8 (H, W) array, or a bool mask as 0/255, as PNG atomically."""
    arr = np.asarray(array)
    if arr.dtype == bool:
        arr = arr.astype(np.uint8) * 255
    if arr.dtype != np.uint8 or arr.ndim not in (2, 3):
        raise DatasetError(f"{path}: expected a uint8 image, got {arr.dtype} {arr.shape}")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(arr))
    if not ok:
        raise OutputError(f"{path}: PNG encoding failed")
    with atomic_output(path) as tmp:
        tmp.write_bytes(buf.tobytes())


def read_png(path: str | os.PathLike) -> np.ndarray:
    """Read a PNG written by :func:`write_png` (uint8 (H, W))."""
    p = Path(path)
    if not p.is_file():
        raise DatasetError(f"{p}: missing dataset file")
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"{p}: not a readable PNG")
    return img


def write_npy(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write an array as .npy atomically."""
    with atomic_output(path, suffix=".npy") as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, np.asarray(array), allow_pickle=False)


def read_npy(path: str | os.PathLike) -> np.ndarray:
    """Read a .npy file (no pickles)."""
    p = Path(path)
    if not p.is_file():
        raise DatasetError(f"{p}: missing dataset file")
    try:
        return np.load(p, allow_pickle=False)
    except (ValueError, OSError) as err:
        raise DatasetError(f"{p}: not a readable .npy file ({err})") from None


# ---------------------------------------------------------------------------------------------
# manifest and meta


def read_manifest(path: str | os.PathLike) -> list[dict]:
    """Read a JSON-lines manifest. A truncated last line (interrupted append) is ignored; a bad
    line elsewhere raises :class:`DatasetError`. Missing file -> empty list."""
    p = Path(path)
    if not p.exists():
        return []
    text = p.read_text(encoding="utf-8")
    lines = text.split("\n")
    complete = lines[:-1]  # the part after the last newline was never finished
    entries = []
    for number, line in enumerate(complete, start=1):
        if not line.strip():
            continue
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            raise DatasetError(f"{p}: line {number} is not valid JSON") from None
        if not isinstance(entry, dict) or "index" not in entry:
            raise DatasetError(f"{p}: line {number} is not a pair entry")
        entries.append(entry)
    return entries


def append_manifest(path: str | os.PathLike, entries: Sequence[dict]) -> None:
    """Append entries with one write + fsync, so a group of entries lands together or not at all
    (a torn write leaves a truncated last line, which :func:`read_manifest` drops)."""
    if not entries:
        return
    data = "".join(json_line(e) + "\n" for e in entries).encode("utf-8")
    with open(path, "ab") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def rewrite_manifest(path: str | os.PathLike, entries: Iterable[dict]) -> None:
    """Replace the manifest atomically with ``entries`` sorted by index."""
    ordered = sorted(entries, key=lambda e: e["index"])
    with atomic_output(path, suffix=".jsonl") as tmp:
        tmp.write_text("".join(json_line(e) + "\n" for e in ordered), encoding="utf-8")


def make_meta(kind: str, config: dict, seed: int, source: dict) -> dict:
    """The identity part of meta.json (JSON-serialisable, deterministic)."""
    if kind not in KINDS:
        raise DatasetError(f"unknown dataset kind {kind!r} (expected one of {KINDS})")
    meta = {"format": FORMAT, "version": FORMAT_VERSION, "kind": kind, "config": config,
            "seed": int(seed), "source": source}
    # Round-trip through JSON so tuples compare equal to what is read back later.
    return json.loads(json.dumps(meta))


def read_meta(root: str | os.PathLike) -> dict:
    """Read ``root/meta.json``; raise :class:`DatasetError` if missing or not a pair dataset."""
    p = Path(root) / META
    if not p.is_file():
        raise DatasetError(f"{Path(root)}: not a pair dataset (no {META})")
    try:
        meta = json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError:
        raise DatasetError(f"{p}: not valid JSON") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise DatasetError(f"{p}: not a nacmosaic pair dataset")
    if meta.get("version") != FORMAT_VERSION:
        raise DatasetError(f"{p}: format version {meta.get('version')} (this code reads {FORMAT_VERSION})")
    if meta.get("kind") not in KINDS:
        raise DatasetError(f"{p}: unknown dataset kind {meta.get('kind')!r}")
    return meta


def write_meta(root: str | os.PathLike, meta: dict, counts: dict | None = None) -> None:
    """Write meta.json atomically (identity plus ``counts``)."""
    full = dict(meta)
    full["counts"] = counts or {}
    with atomic_output(Path(root) / META, suffix=".json") as tmp:
        tmp.write_text(json.dumps(full, sort_keys=True, indent=2) + "\n", encoding="utf-8")


def check_output_dataset(root: str | os.PathLike, meta: dict) -> list[dict]:
    """Validate an output directory for writing a dataset with identity ``meta``; writes nothing.

    Returns the entries already written (for resuming). Raises :class:`OutputError` if ``root``
    is a file, a non-empty directory that is not a dataset, or a dataset with another identity
    (kind, config, seed or source).
    """
    out = Path(root)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: exists and is not a directory")
    if not out.exists() or not any(out.iterdir()):
        return []
    if not (out / META).is_file():
        raise OutputError(f"{out}: directory is not empty and holds no {META}; choose an empty or new --out")
    try:
        existing = read_meta(out)
    except DatasetError as err:
        raise OutputError(str(err)) from None
    for key in _IDENTITY_KEYS:
        if existing.get(key) != meta.get(key):
            raise OutputError(
                f"{out}: holds another dataset (different {key}); choose another --out")
    try:
        return read_manifest(out / MANIFEST)
    except DatasetError as err:
        raise OutputError(str(err)) from None


def begin_dataset(root: str | os.PathLike, meta: dict, keep: Sequence[dict]) -> None:
    """Create the directory and meta.json, and make the manifest hold exactly ``keep`` (drops a
    truncated last line or entries a caller found incomplete)."""
    out = Path(root)
    out.mkdir(parents=True, exist_ok=True)
    if not (out / META).is_file():
        write_meta(out, meta, {})
    manifest = out / MANIFEST
    if not manifest.exists() or read_manifest(manifest) != list(keep) or not _ends_cleanly(manifest):
        rewrite_manifest(manifest, keep)


def finish_dataset(root: str | os.PathLike, meta: dict, counts: dict) -> list[dict]:
    """Sort the manifest by index (a resumed run may have appended out of order) and record counts."""
    out = Path(root)
    entries = read_manifest(out / MANIFEST)
    if [e["index"] for e in entries] != sorted(e["index"] for e in entries):
        rewrite_manifest(out / MANIFEST, entries)
        entries = read_manifest(out / MANIFEST)
    write_meta(out, meta, counts)
    return entries


def _ends_cleanly(path: Path) -> bool:
    size = path.stat().st_size
    if size == 0:
        return True
    with open(path, "rb") as fh:
        fh.seek(size - 1)
        return fh.read(1) == b"\n"


def pair_rng(seed: int, index: int) -> np.random.Generator:
    """The RNG of one pair (or camera group): derived from (seed, index) only, so any subset of
    pairs can be (re)generated in any order with the same result."""
    return np.random.default_rng([int(seed), int(index)])


# ---------------------------------------------------------------------------------------------
# shadow masks and correspondence sampling


def masked_shadow(shadow: np.ndarray, opening: int = 2) -> np.ndarray:
    """Shadow pixels where correspondences are not sampled: the shadow mask after a binary opening
    with a (2*opening+1)-pixel square, i.e. shadow areas at least that wide ("large" shadows);
    thin slivers and isolated shadow pixels stay usable. ``opening=0`` masks every shadow pixel."""
    mask = np.asarray(shadow, dtype=bool)
    if opening <= 0:
        return mask.copy()
    size = 2 * int(opening) + 1
    kernel = np.ones((size, size), np.uint8)
    return cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, kernel).astype(bool)


def sample_correspondences(
    map_points: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    shape0: tuple[int, int],
    n: int,
    rng: np.random.Generator,
    exclude0: np.ndarray | None = None,
    exclude1: np.ndarray | None = None,
    shape1: tuple[int, int] | None = None,
) -> np.ndarray:
    """Sample up to ``n`` ground-truth correspondences ``(N, 4)`` rows ``x0, y0, x1, y1``.

    Candidates are pixel centres of image0 (shape ``(H0, W0)``) not in ``exclude0``; each is mapped
    with ``map_points(xy0) -> (xy1, valid)``; kept if valid, inside image1 and its nearest pixel
    of image1 is not in ``exclude1`` (bool (H1, W1), True = masked, e.g. :func:`masked_shadow`).
    """
    h0, w0 = shape0
    h1, w1 = shape1 if shape1 is not None else (exclude1.shape if exclude1 is not None else shape0)
    free = np.ones(h0 * w0, bool) if exclude0 is None else ~np.asarray(exclude0, bool).ravel()
    candidates = np.flatnonzero(free)
    if n <= 0 or candidates.size == 0:
        return np.zeros((0, 4), np.float64)
    # Draw a pool larger than n so that points lost to occlusion or masks are replaced.
    pool = rng.choice(candidates, size=min(candidates.size, max(20 * n, 256)), replace=False)
    xy0 = np.stack([pool % w0, pool // w0], axis=1).astype(np.float64)
    xy1, valid = map_points(xy0)
    xy1 = np.asarray(xy1, np.float64)
    valid = np.asarray(valid, bool) & np.all(np.isfinite(xy1), axis=1)
    col = np.rint(np.where(valid, xy1[:, 0], 0)).astype(np.int64)
    row = np.rint(np.where(valid, xy1[:, 1], 0)).astype(np.int64)
    valid &= (col >= 0) & (col < w1) & (row >= 0) & (row < h1)
    if exclude1 is not None:
        ex1 = np.asarray(exclude1, bool)
        valid &= ~ex1[np.clip(row, 0, h1 - 1), np.clip(col, 0, w1 - 1)]
    keep = np.flatnonzero(valid)[:n]
    return np.concatenate([xy0[keep], xy1[keep]], axis=1)


# ---------------------------------------------------------------------------------------------
# ground-truth mappings


@dataclass(frozen=True)
class OrthoMapping:
    """Ortho pair: point (x, y) of image0 is (x + dx, y + dy) of image1 (pixels)."""

    dx: float
    dy: float
    shape1: tuple[int, int]

    def __call__(self, xy0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xy0 = np.asarray(xy0, np.float64).reshape(-1, 2)
        xy1 = xy0 + np.array([self.dx, self.dy])
        h1, w1 = self.shape1
        valid = ((xy1[:, 0] >= -0.5) & (xy1[:, 0] < w1 - 0.5)
                 & (xy1[:, 1] >= -0.5) & (xy1[:, 1] < h1 - 0.5))
        return xy1, valid


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera: ``K`` (3x3, pixel-centre origin), ``R`` world->camera, ``position`` (m)."""

    K: np.ndarray
    R: np.ndarray
    position: np.ndarray
    width: int
    height: int

    @classmethod
    def from_json(cls, d: dict) -> "CameraModel":
        return cls(np.asarray(d["K"], np.float64), np.asarray(d["R"], np.float64),
                   np.asarray(d["position"], np.float64), int(d["width"]), int(d["height"]))

    @classmethod
    def from_camera(cls, camera: Any) -> "CameraModel":
        """From any object with ``K``, ``R``, ``position``, ``width``, ``height``."""
        return cls(np.asarray(camera.K, np.float64), np.asarray(camera.R, np.float64),
                   np.asarray(camera.position, np.float64), int(camera.width), int(camera.height))

    def to_json(self) -> dict:
        return {"K": np.round(self.K, 10).tolist(), "R": np.round(self.R, 12).tolist(),
                "position": np.round(self.position, 6).tolist(),
                "width": self.width, "height": self.height}

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) m -> image points (N, 2) and camera-z depth (N,) m."""
        pc = (np.asarray(points, np.float64).reshape(-1, 3) - self.position) @ self.R.T
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uvw = pc @ self.K.T
            xy = uvw[:, :2] / uvw[:, 2:3]
        return xy, z

    def unproject(self, xy: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Image points (N, 2) with camera-z depth (N,) m -> world points (N, 3) m."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) @ np.linalg.inv(self.K).T
        pc = rays * np.asarray(depth, np.float64).reshape(-1, 1)
        return pc @ self.R + self.position


def bilinear(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Sample ``image`` (H, W) at (x, y) points (pixel-centre origin) bilinearly; NaN outside or
    where any of the four neighbours is NaN."""
    img = np.asarray(image, np.float64)
    h, w = img.shape
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    x, y = xy[:, 0], xy[:, 1]
    out = np.full(len(xy), np.nan)
    inside = np.isfinite(x) & np.isfinite(y) & (x >= 0) & (y >= 0) & (x <= w - 1) & (y <= h - 1)
    xi, yi = x[inside], y[inside]
    x0 = np.minimum(np.floor(xi).astype(np.int64), w - 2 if w > 1 else 0)
    y0 = np.minimum(np.floor(yi).astype(np.int64), h - 2 if h > 1 else 0)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = xi - x0, yi - y0
    out[inside] = (img[y0, x0] * (1 - fx) * (1 - fy) + img[y0, x1] * fx * (1 - fy)
                   + img[y1, x0] * (1 - fx) * fy + img[y1, x1] * fx * fy)
    return out


@dataclass(frozen=True)
class PerspectiveMapping:
    """Perspective pair: lift image0 points with depth0, project into camera 1, and reject points
    that fall outside image1 or behind terrain seen in depth1 (occlusion check with tolerance
    ``max(abs_tol_m, rel_tol * depth)``)."""

    camera0: CameraModel
    camera1: CameraModel
    depth0: np.ndarray
    depth1: np.ndarray
    rel_tol: float = 0.01
    abs_tol_m: float = 5.0

    def __call__(self, xy0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xy0 = np.asarray(xy0, np.float64).reshape(-1, 2)
        d0 = bilinear(self.depth0, xy0)
        ok = np.isfinite(d0) & (d0 > 0)
        world = self.camera0.unproject(xy0, np.where(ok, d0, 1.0))
        xy1, z1 = self.camera1.project(world)
        ok &= z1 > 0
        d1 = bilinear(self.depth1, np.where(ok[:, None], xy1, np.nan))
        ok &= np.isfinite(d1) & (np.abs(d1 - z1) <= np.maximum(self.abs_tol_m, self.rel_tol * np.abs(z1)))
        xy1 = np.where(ok[:, None], xy1, np.nan)
        return xy1, ok


# ---------------------------------------------------------------------------------------------
# loading


def sun_to_json(sun: Sun) -> dict:
    """``{"azimuth_deg", "elevation_deg"}`` of a sun (manifest form)."""
    return {"azimuth_deg": float(sun.azimuth_deg), "elevation_deg": float(sun.elevation_deg)}


def sun_from_json(d: dict) -> Sun:
    """Inverse of :func:`sun_to_json`."""
    return Sun(azimuth_deg=float(d["azimuth_deg"]), elevation_deg=float(d["elevation_deg"]))


def _angle_diffs(sun0: Sun, sun1: Sun) -> tuple[float, float]:
    daz = abs(sun0.azimuth_deg - sun1.azimuth_deg) % 360.0
    return min(daz, 360.0 - daz), abs(sun0.elevation_deg - sun1.elevation_deg)


@dataclass(frozen=True)
class PairSample:
    """One pair: uint8 images (H, W), bool shadow masks (True = cast shadow), sun angles, sampled
    correspondences (N, 4) ``x0, y0, x1, y1`` and the ground-truth mapping of image0 points."""

    index: int
    kind: str
    image0: np.ndarray
    image1: np.ndarray
    shadow0: np.ndarray
    shadow1: np.ndarray
    sun0: Sun
    sun1: Sun
    correspondences: np.ndarray
    mapping: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] = field(repr=False)
    entry: dict = field(repr=False, default_factory=dict)

    def map_points(self, xy0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ground-truth location in image1 of image0 points: ``(xy1 (N, 2), valid (N,) bool)``;
        invalid where the point leaves image1 (or, for perspective, is occluded / off terrain)."""
        return self.mapping(xy0)

    @property
    def azimuth_difference_deg(self) -> float:
        """Absolute sun azimuth difference, wrapped to 0-180 deg."""
        return _angle_diffs(self.sun0, self.sun1)[0]

    @property
    def elevation_difference_deg(self) -> float:
        """Absolute sun elevation difference (deg)."""
        return _angle_diffs(self.sun0, self.sun1)[1]


class PairDataset:
    """A pair dataset directory read through its manifest; ``ds[i]`` loads pair ``i`` lazily."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.meta = read_meta(self.root)
        self.kind: str = self.meta["kind"]
        self.entries: list[dict] = read_manifest(self.root / MANIFEST)

    def __len__(self) -> int:
        return len(self.entries)

    def __repr__(self) -> str:
        return f"PairDataset({str(self.root)!r}, kind={self.kind!r}, pairs={len(self)})"

    def _file(self, entry: dict, key: str) -> Path:
        rel = entry.get(key)
        if not isinstance(rel, str) or Path(rel).is_absolute() or ".." in Path(rel).parts:
            raise DatasetError(f"{self.root / MANIFEST}: entry {entry.get('index')} has a bad {key!r} path")
        return self.root / rel

    def __getitem__(self, i: int) -> PairSample:
        if not -len(self) <= i < len(self):
            raise IndexError(f"pair {i} out of range for {len(self)} pairs")
        e = self.entries[i]
        try:
            image0, image1 = read_png(self._file(e, "image0")), read_png(self._file(e, "image1"))
            shadow0 = read_png(self._file(e, "shadow0")) > 0
            shadow1 = read_png(self._file(e, "shadow1")) > 0
            sun0, sun1 = sun_from_json(e["sun0"]), sun_from_json(e["sun1"])
            corr = np.asarray(e.get("correspondences", []), np.float64).reshape(-1, 4)
            if self.kind == "ortho":
                dx, dy = e["offset"]
                mapping: Callable = OrthoMapping(float(dx), float(dy), image1.shape[:2])
            else:
                mapping = PerspectiveMapping(
                    CameraModel.from_json(e["camera0"]), CameraModel.from_json(e["camera1"]),
                    read_npy(self._file(e, "depth0")), read_npy(self._file(e, "depth1")))
        except (KeyError, TypeError, ValueError) as err:
            if isinstance(err, NacMosaicError):
                raise
            raise DatasetError(f"{self.root / MANIFEST}: entry {e.get('index')} is malformed ({err!r})") from None
        return PairSample(int(e["index"]), self.kind, image0, image1, shadow0, shadow1, sun0, sun1,
                          corr, mapping, e)


def load_dataset(path: str | os.PathLike) -> PairDataset:
    """Open a pair dataset directory written by :mod:`synth.pairs` or :mod:`synth.persp_pairs`."""
    return PairDataset(path)
