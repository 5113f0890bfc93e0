"""Bundled matcher weights and the manifest that describes an exported LoFTR model.

An exported model is two ONNX graphs (coarse and fine) plus a JSON sidecar, the *manifest*. The
manifest records the graph files (relative to the manifest), their sha256, the model config, the
strides and the matching thresholds; see ``nacmosaic/models/README.md`` for the schema. Every graph
is checked against its sha256 before ONNX Runtime opens it, so a truncated or swapped file fails
with :class:`~nacbase.errors.ModelError` instead of matching badly.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from nacbase.errors import ModelError

MODELS_DIR = Path(__file__).resolve().parent
BUNDLED_MANIFEST = "loftr.json"


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file, read in chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(chunk), b""):
            digest.update(block)
    return digest.hexdigest()


def verify_sha256(path: str | os.PathLike, expected: str) -> None:
    """Raise :class:`ModelError` unless ``path`` exists and its sha256 equals ``expected``."""
    p = Path(path)
    if not p.is_file():
        raise ModelError(f"{p}: model file is missing")
    actual = sha256_file(p)
    if actual.lower() != str(expected).lower():
        raise ModelError(f"{p}: sha256 mismatch (expected {expected[:12]}..., got {actual[:12]}...); "
                         "the file is corrupt or not the one the manifest describes")


@dataclass(frozen=True)
class ModelManifest:
    """An exported LoFTR model: graph paths, checksums and matching parameters.

    Strides are pixels of the working image per feature cell. ``coarse_offset`` is the pixel-centre
    coordinate of coarse cell (0, 0) (a cell (c, r) sits at ``coarse_stride * (c, r) + coarse_offset``
    in (x, y) pixels, (0, 0) the centre of the top-left pixel). ``threshold`` is the default
    dual-softmax confidence threshold; ``border_rm`` the coarse cells dropped at each edge.
    """

    path: Path
    coarse: Path
    fine: Path
    coarse_sha256: str | None
    fine_sha256: str | None
    coarse_stride: int = 8
    fine_stride: int = 2
    fine_window: int = 5
    coarse_offset: float = 0.0
    threshold: float = 0.2
    border_rm: int = 2
    name: str = "loftr"
    config: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    def verify(self) -> None:
        """Check both graphs against their recorded sha256 (ModelError on mismatch)."""
        for graph, digest in ((self.coarse, self.coarse_sha256), (self.fine, self.fine_sha256)):
            if digest is None:
                raise ModelError(f"{self.path}: manifest records no sha256 for {graph.name}")
            verify_sha256(graph, digest)


def _pick(data: dict, *keys, default=None):
    """First present key, looked up at the top level and under ``strides`` / ``matching``."""
    for scope in (data, data.get("strides", {}), data.get("matching", {}), data.get("thresholds", {})):
        if not isinstance(scope, dict):
            continue
        for key in keys:
            if key in scope and scope[key] is not None:
                return scope[key]
    return default


def _graph_entry(data: dict, role: str, base: Path, manifest: Path) -> tuple[Path, str | None]:
    entry = data.get(role)
    if entry is None and isinstance(data.get("graphs"), dict):
        entry = data["graphs"].get(role)
    if entry is None:
        entry = data.get(f"{role}_file") or data.get(f"{role}_onnx")
    if isinstance(entry, str):
        shas = data.get("sha256") if isinstance(data.get("sha256"), dict) else {}
        return base / entry, data.get(f"{role}_sha256") or shas.get(role)
    if isinstance(entry, dict):
        name = entry.get("file") or entry.get("path")
        if not name:
            raise ModelError(f"{manifest}: manifest entry {role!r} names no file")
        return base / name, entry.get("sha256")
    raise ModelError(f"{manifest}: manifest lists no {role} graph")


def read_manifest(path: str | os.PathLike) -> ModelManifest:
    """Parse a model manifest (the export's JSON sidecar). ModelError when unreadable or incomplete."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError:
        raise ModelError(f"{p}: model manifest not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ModelError(f"{p}: not a readable model manifest ({err.__class__.__name__})") from None
    if not isinstance(data, dict):
        raise ModelError(f"{p}: model manifest is not a JSON object")
    base = p.parent
    coarse, coarse_sha = _graph_entry(data, "coarse", base, p)
    fine, fine_sha = _graph_entry(data, "fine", base, p)
    config = data.get("config") if isinstance(data.get("config"), dict) else {}
    try:
        return ModelManifest(
            path=p, coarse=coarse, fine=fine, coarse_sha256=coarse_sha, fine_sha256=fine_sha,
            coarse_stride=int(_pick(data, "coarse_stride", "stride_c", default=8)),
            fine_stride=int(_pick(data, "fine_stride", "stride_f", default=2)),
            fine_window=int(_pick(data, "fine_window", "fine_window_size", default=5)),
            coarse_offset=float(_pick(data, "coarse_offset", default=0.0)),
            threshold=float(_pick(data, "threshold", "thr", "coarse_threshold", default=0.2)),
            border_rm=int(_pick(data, "border_rm", default=2)),
            name=str(data.get("name") or data.get("config_name") or p.stem),
            config=config,
            meta={k: v for k, v in data.items() if k not in ("coarse", "fine", "graphs", "config")},
        )
    except (TypeError, ValueError) as err:
        raise ModelError(f"{p}: bad value in model manifest ({err})") from None


def find_manifest(model_path: str | os.PathLike | None) -> Path:
    """The manifest for a user-given model path, or the bundled one for ``None``.

    Accepts the manifest itself (``*.json``), one of its graphs (``NAME.onnx``, ``NAME.coarse.onnx``
    next to ``NAME.json``), or a folder holding exactly one manifest.
    """
    if model_path is None:
        bundled = MODELS_DIR / BUNDLED_MANIFEST
        if not bundled.is_file():
            raise ModelError(f"no bundled LoFTR model is installed ({bundled} is missing); "
                             "pass --model PATH (an exported model) or use --matcher sift")
        return bundled
    p = Path(model_path)
    if p.is_dir():
        found = sorted(q for q in p.glob("*.json") if _looks_like_manifest(q))
        if len(found) != 1:
            raise ModelError(f"{p}: expected exactly one model manifest (*.json) in the folder, found {len(found)}")
        return found[0]
    if not p.exists():
        raise ModelError(f"{p}: model file not found")
    if p.suffix.lower() == ".json":
        return p
    candidates = [p.with_suffix(".json")]
    stem = p.name
    for tag in (".coarse.onnx", ".fine.onnx", "_coarse.onnx", "_fine.onnx", ".onnx"):
        if stem.lower().endswith(tag):
            candidates.append(p.with_name(stem[: -len(tag)] + ".json"))
    for cand in candidates:
        if cand.is_file():
            return cand
    raise ModelError(f"{p}: no model manifest (JSON sidecar with the coarse/fine graphs and sha256) next to it")


def _looks_like_manifest(path: Path) -> bool:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and ("coarse" in data or "graphs" in data)


def write_manifest(path: str | os.PathLike, coarse: str | os.PathLike, fine: str | os.PathLike,
                   **fields) -> dict:
    """Write a manifest for two graph files lying in the manifest's folder, with their sha256.

    ``fields``: the other keys of the schema (``name``, ``config``, ``coarse_stride``, ``threshold``,
    ...). Returns the JSON object written.
    """
    from nacbase.atomic import atomic_output

    p = Path(path)
    data = {
        "format": "nacmosaic-loftr-onnx",
        "version": 1,
        "coarse": {"file": Path(coarse).name, "sha256": sha256_file(coarse)},
        "fine": {"file": Path(fine).name, "sha256": sha256_file(fine)},
        **fields,
    }
    with atomic_output(p) as tmp:
        tmp.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n")
    return data
