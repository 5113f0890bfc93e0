"""LoFTR on ONNX Runtime: the app's learned matcher, no torch needed, and the ``loftr`` matcher factory.

The exported model is two graphs described by a manifest (:mod:`nacmosaic.match.manifest`):

- coarse: ``image0``, ``image1`` float32 (1, 1, H, W) in [0, 1] -> ``feat_c0`` (1, L0, C),
  ``feat_c1`` (1, L1, C), the matching features of the coarse cells (row-major, L = (H/8) * (W/8)),
  and the fine feature maps ``feat_f0``, ``feat_f1`` (1, Cf, H/2, W/2) (any further outputs are
  passed on to the fine graph by name). The manifest marks this with ``"coarse_output":
  "features"`` and records ``coarse_temperature`` T of the similarity ``S = feat_c0 feat_c1^T / T``;
- fine: the fine feature maps and the selected cell indices ``b_ids``, ``i_ids``, ``j_ids`` (M,) ->
  (M, 3): the expected sub-cell offset (dx, dy) in [-1, 1] half-window units and its std.

Everything between and around the graphs is :class:`~nacmosaic.match.loftr.LoftrPipeline`.
"""

from __future__ import annotations

import os

import numpy as np

from nacbase.errors import ModelError
from nacmosaic.match.base import register_matcher
from nacmosaic.match.dual_softmax import CoarseFeatures
from nacmosaic.match.loftr import LoftrPipeline
from nacmosaic.match.manifest import (
    COARSE_OUTPUT_FEATURES,
    ModelManifest,
    find_model_manifest,
    read_model_manifest,
)
from nacmosaic.match.options import LoftrOptions
from nacmosaic.match.refine import PatchRefiner
from nacmosaic.match.runtime import open_session


class LoftrOnnxMatcher(LoftrPipeline):
    """LoFTR (coarse + fine ONNX graphs) on ONNX Runtime.

    ``model_path``: an exported model (manifest ``*.json``, one of its graphs, or its folder); None
    picks the bundled model. Every graph is sha256-verified against its manifest before loading.
    ``options``: the matching settings (a None threshold or border: the manifest's).
    ``providers``: ONNX Runtime execution providers (default CPU).
    """

    def __init__(self, model_path: str | os.PathLike | None = None, options: LoftrOptions = LoftrOptions(),
                 providers: list[str] | None = None) -> None:
        self.manifest: ModelManifest = read_model_manifest(find_model_manifest(model_path))
        self.manifest.verify()
        m = self.manifest
        self.coarse_stride, self.fine_stride = m.coarse_stride, m.fine_stride
        self.fine_window, self.coarse_offset = m.fine_window, m.coarse_offset
        super().__init__(options, m.threshold, m.border_rm)
        providers = list(providers) if providers else ["CPUExecutionProvider"]
        self._coarse = open_session(m.coarse, providers)
        self._fine = open_session(m.fine, providers)
        self._coarse_in = [i.name for i in self._coarse.get_inputs()]
        self._coarse_out = [o.name for o in self._coarse.get_outputs()]
        self._fine_inputs = {i.name: i.type for i in self._fine.get_inputs()}
        if m.meta.get("coarse_output") != COARSE_OUTPUT_FEATURES:
            raise ModelError(f"{m.path}: model exported in the old format (coarse graph returns the full "
                             "confidence matrix); re-export it with `nacmosaic export CHECKPOINT -o STEM`")
        try:
            self.temperature = float(m.meta["coarse_temperature"])
        except (KeyError, TypeError, ValueError):
            raise ModelError(f"{m.path}: manifest lacks a numeric coarse_temperature") from None
        if not self.temperature > 0:
            raise ModelError(f"{m.path}: coarse_temperature {self.temperature} must be positive")
        if len(self._coarse_in) != 2 or len(self._coarse_out) < 4:
            raise ModelError(f"{m.coarse}: expected a coarse graph with 2 inputs and at least 4 outputs")
        # A graph exported with static shapes only runs at that size; resize both images to it.
        shape = self._coarse.get_inputs()[0].shape
        if len(shape) == 4 and all(isinstance(d, int) and d > 0 for d in shape[2:]):
            self.fixed_hw = (int(shape[2]), int(shape[3]))
        if m.refine is not None:
            self.refiner = _refiner(m, providers)

    def _run_coarse(self, t0, t1):
        outs = self._coarse.run(None, {self._coarse_in[0]: t0, self._coarse_in[1]: t1})
        state = dict(zip(self._coarse_out, outs))
        # Graphs that name their outputs differently still work by position.
        for k, canonical in enumerate(("feat_c0", "feat_c1", "feat_f0", "feat_f1")):
            if canonical not in state:
                state[canonical] = outs[k]
        f0, f1 = state.pop("feat_c0"), state.pop("feat_c1")
        if f0.ndim != 3 or f0.shape[0] != 1 or f1.ndim != 3 or f1.shape[0] != 1 or f0.shape[2] != f1.shape[2]:
            raise ModelError(f"{self.manifest.coarse}: coarse graph returned features of shapes {f0.shape}, {f1.shape}")
        coarse = CoarseFeatures(np.ascontiguousarray(f0[0], np.float32), np.ascontiguousarray(f1[0], np.float32),
                                self.temperature)
        return coarse, state

    def _run_fine(self, state, i_ids, j_ids):
        ids = {"b_ids": np.zeros_like(i_ids), "i_ids": i_ids, "j_ids": j_ids}
        feeds = {}
        for name, type_str in self._fine_inputs.items():
            if name in ids:
                feeds[name] = ids[name].astype(np.int32 if "int32" in type_str else np.int64)
            elif name in state:
                feeds[name] = state[name]
            else:
                raise ModelError(f"{self.manifest.fine}: fine graph input {name!r} is not produced by the coarse graph")
        return self._fine.run(None, feeds)[0]

    def _swap_state(self, state):
        # the fine graph's per-image inputs come in pairs named ...0 / ...1 (feat_f0, feat_f1)
        swapped = dict(state)
        for name in state:
            if name.endswith("0") and name[:-1] + "1" in state:
                swapped[name], swapped[name[:-1] + "1"] = state[name[:-1] + "1"], state[name]
        return swapped


def _refiner(m: ModelManifest, providers: list[str]) -> PatchRefiner:
    """The manifest's refinement stage with its recorded settings (defaults where it records none)."""
    settings = m.refine_settings
    try:
        patch = int(settings["patch"])
        extra = {k: type_(settings[k]) for k, type_ in (("max_scale_px", float), ("max_correction_px", float),
                                                         ("iterations", int)) if k in settings}
    except (KeyError, TypeError, ValueError):
        raise ModelError(f"{m.path}: refine entry lacks a valid patch size or setting") from None
    return PatchRefiner(m.refine, patch, providers=providers, **extra)


@register_matcher("loftr")
def _make_loftr(model_path: str | os.PathLike | None = None, providers: list[str] | None = None,
                **options) -> LoftrOnnxMatcher:
    """``get_matcher("loftr")`` / ``onnx:PATH``: ``options`` are :class:`LoftrOptions` fields (a None
    value takes the default); any other name raises :class:`~nacbase.errors.ParameterError`."""
    return LoftrOnnxMatcher(model_path, LoftrOptions.from_kwargs(**options), providers)
