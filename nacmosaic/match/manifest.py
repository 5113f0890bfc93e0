"""The model manifest: the JSON sidecar that describes an exported LoFTR model, its one reader and
writer (with :func:`add_refine_graph` for the optional refinement graph), checksum verification
and the lookup of the bundled model.

An exported model is two ONNX graphs (coarse and fine) plus the manifest. The manifest records the
graph files (relative to the manifest) with their sha256, the model config, the strides and the
matching defaults; ``nacmosaic/models/README.md`` gives the schema. Every graph is checked against
its sha256 before ONNX Runtime opens it, so a truncated or swapped file fails with
:class:`~nacbase.errors.ModelError` instead of matching badly. The bundled model lies in
``nacmosaic/models/`` (weights only).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from nacbase.atomic import atomic_output
from nacbase.errors import ModelError

#: the folder of the bundled model's files
MODELS_DIR = Path(__file__).resolve().parent.parent / "models"
#: the bundled model's manifest, in :data:`MODELS_DIR`
BUNDLED_MANIFEST = "loftr.json"
#: the manifest's ``format`` marker
MANIFEST_FORMAT = "nacmosaic-loftr-onnx"
#: manifest version: 2 = the coarse graph returns matching features instead of the confidence matrix
MANIFEST_VERSION = 2
#: ``coarse_output`` marker of a coarse graph that returns matching features (older exports returned
#: the full confidence matrix, which needs gigabytes at 1024 px and is no longer accepted)
COARSE_OUTPUT_FEATURES = "features"
#: bytes read at a time when hashing a graph
_HASH_CHUNK = 1 << 20
#: manifest keys that become fields of their own rather than :attr:`ModelManifest.meta`
_OWN_KEYS = ("coarse", "fine", "config", "refine")


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of a file, read in chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(_HASH_CHUNK), b""):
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
    ``meta``: every other key of the manifest (``coarse_output``, ``coarse_temperature``, ...).
    ``refine`` / ``refine_sha256`` / ``refine_settings``: the optional full-resolution refinement
    graph (:mod:`nacmosaic.match.refine`) and its entry's other keys (``patch``, acceptance
    settings); None / {} for a model without one.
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
    refine: Path | None = None
    refine_sha256: str | None = None
    refine_settings: dict = field(default_factory=dict)

    def verify(self) -> None:
        """Check every graph against its recorded sha256 (ModelError on mismatch)."""
        graphs = [(self.coarse, self.coarse_sha256), (self.fine, self.fine_sha256)]
        if self.refine is not None:
            graphs.append((self.refine, self.refine_sha256))
        for graph, digest in graphs:
            if digest is None:
                raise ModelError(f"{self.path}: manifest records no sha256 for {graph.name}")
            verify_sha256(graph, digest)


def _graph_entry(data: dict, role: str, manifest: Path) -> tuple[Path, str | None]:
    entry = data.get(role)
    if entry is None:
        raise ModelError(f"{manifest}: manifest lists no {role} graph")
    if not isinstance(entry, dict) or not entry.get("file"):
        raise ModelError(f"{manifest}: manifest entry {role!r} names no file")
    return manifest.parent / entry["file"], entry.get("sha256")


def _value(data: dict, key: str, default):
    value = data.get(key)
    return default if value is None else value


def read_model_manifest(path: str | os.PathLike) -> ModelManifest:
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
    coarse, coarse_sha = _graph_entry(data, "coarse", p)
    fine, fine_sha = _graph_entry(data, "fine", p)
    config = data.get("config") if isinstance(data.get("config"), dict) else {}
    refine, refine_sha = _graph_entry(data, "refine", p) if data.get("refine") is not None else (None, None)
    refine_settings = {k: v for k, v in (data.get("refine") or {}).items() if k not in ("file", "sha256")}
    defaults = ModelManifest(p, coarse, fine, None, None)
    try:
        return ModelManifest(
            path=p, coarse=coarse, fine=fine, coarse_sha256=coarse_sha, fine_sha256=fine_sha,
            coarse_stride=int(_value(data, "coarse_stride", defaults.coarse_stride)),
            fine_stride=int(_value(data, "fine_stride", defaults.fine_stride)),
            fine_window=int(_value(data, "fine_window", defaults.fine_window)),
            coarse_offset=float(_value(data, "coarse_offset", defaults.coarse_offset)),
            threshold=float(_value(data, "threshold", defaults.threshold)),
            border_rm=int(_value(data, "border_rm", defaults.border_rm)),
            name=str(data.get("name") or p.stem),
            config=config,
            meta={k: v for k, v in data.items() if k not in _OWN_KEYS},
            refine=refine, refine_sha256=refine_sha, refine_settings=refine_settings,
        )
    except (TypeError, ValueError) as err:
        raise ModelError(f"{p}: bad value in model manifest ({err})") from None


def write_model_manifest(path: str | os.PathLike, coarse: str | os.PathLike, fine: str | os.PathLike, *,
                         name: str, coarse_temperature: float, coarse_stride: int, fine_stride: int,
                         fine_window: int, coarse_offset: float, threshold: float, border_rm: int,
                         config: dict | None = None, graph_io: dict[str, dict] | None = None,
                         meta: dict | None = None) -> ModelManifest:
    """Write the manifest of two graph files lying in the manifest's folder, with their sha256, and
    return it as read back.

    ``coarse_temperature``: T of the coarse similarity ``S = feat_c0 feat_c1^T / T``. Strides and
    ``coarse_offset`` in working-image pixels, ``threshold`` / ``border_rm`` the matching defaults
    (see :class:`ModelManifest`). ``graph_io``: optional ``{"coarse": {"inputs": [...], "outputs":
    [...]}, "fine": ...}`` recorded in each graph's entry. ``meta``: further keys, written last
    (provenance such as the checkpoint, the ONNX-vs-torch difference).
    """
    p = Path(path)
    io = graph_io or {}
    graphs = {role: {"file": Path(graph).name, "sha256": sha256_file(graph), **io.get(role, {})}
              for role, graph in (("coarse", coarse), ("fine", fine))}
    data = {
        "format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "name": name, "config": config or {},
        "coarse": graphs["coarse"], "coarse_output": COARSE_OUTPUT_FEATURES,
        # S = feat_c0 @ feat_c1^T / coarse_temperature (1/sqrt(C) is folded into the features)
        "coarse_temperature": float(coarse_temperature), "fine": graphs["fine"],
        "coarse_stride": int(coarse_stride), "fine_stride": int(fine_stride), "fine_window": int(fine_window),
        "coarse_offset": float(coarse_offset), "threshold": float(threshold), "border_rm": int(border_rm),
        **(meta or {}),
    }
    with atomic_output(p) as tmp:
        tmp.write_text(json.dumps(data, indent=2) + "\n")
    return read_model_manifest(p)


def add_refine_graph(path: str | os.PathLike, graph: str | os.PathLike, settings: dict) -> ModelManifest:
    """Record the refinement graph ``graph`` (in the manifest's folder) in the manifest at ``path``
    with its sha256 and ``settings`` (``patch``, acceptance, provenance; see
    :mod:`nacmosaic.match.refine`), replacing any earlier entry; rewritten atomically and
    returned as read back. The coarse and fine entries are left as they are."""
    p = Path(path)
    read_model_manifest(p)  # a readable manifest, or ModelError
    data = json.loads(p.read_text())
    data["refine"] = {"file": Path(graph).name, "sha256": sha256_file(graph), **settings}
    with atomic_output(p) as tmp:
        tmp.write_text(json.dumps(data, indent=2) + "\n")
    return read_model_manifest(p)


def bundled_manifest_path() -> Path | None:
    """The bundled model's manifest, or None when no bundled model is installed."""
    bundled = MODELS_DIR / BUNDLED_MANIFEST
    return bundled if bundled.is_file() else None


def find_model_manifest(model_path: str | os.PathLike | None) -> Path:
    """The manifest for a user-given model path, or the bundled one for ``None``.

    Accepts the manifest itself (``*.json``), one of its graphs (``NAME.onnx``, ``NAME.coarse.onnx``
    next to ``NAME.json``), or a folder holding exactly one manifest.
    """
    if model_path is None:
        bundled = bundled_manifest_path()
        if bundled is None:
            raise ModelError(f"no bundled LoFTR model is installed ({MODELS_DIR / BUNDLED_MANIFEST} is missing); "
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
    return isinstance(data, dict) and "coarse" in data
