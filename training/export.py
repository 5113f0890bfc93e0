"""Export a LoFTR checkpoint to two ONNX graphs plus a JSON sidecar (the model manifest).

``STEM.coarse.onnx``: inputs ``image0``, ``image1`` float32 (1, 1, H, W) in [0, 1] (H, W multiples
of 8, dynamic) -> ``feat_c0``, ``feat_c1`` (1, L, C) coarse matching features (L = H/8 * W/8),
``feat_f0``, ``feat_f1`` (1, 2 Cf, H/2, W/2). The app computes ``S = feat_c0 feat_c1^T / T`` with
T the sidecar's ``coarse_temperature`` and the dual softmax in numpy, in row chunks: a graph
returning the (L, L) confidence needs gigabytes at 1024 px (sidecar ``"coarse_output":
"features"``, version 2; version 1 graphs returned ``conf``).
``STEM.fine.onnx``: inputs ``feat_f0``, ``feat_f1``, ``b_ids``, ``i_ids``, ``j_ids`` (int64 (M,),
M dynamic) -> ``expec_f`` (M, 3) = (dx, dy, std) in half-window units.
``STEM.json``: the manifest (written by :func:`nacmosaic.match.manifest.write_model_manifest`):
config, strides, matching threshold and border, sha256 of both graphs, and the
ONNX-vs-torch difference measured on the tracing sample (features, and the confidence recomputed
from the ONNX features in numpy). Coordinates as in :mod:`training.model`:
point0 = 8 (col0, row0), point1 = 8 (col1, row1) + 4 (dx, dy), pixel-centre convention.

The whole model does not export as one graph (the match count is data dependent), hence the two
graphs with the dual softmax and mutual-nearest-neighbour selection done in numpy between them.
"""

from __future__ import annotations

import logging
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from nacbase.atomic import atomic_output, check_output_path
from nacbase.errors import ModelError, ParameterError
from nacmosaic.match.dual_softmax import CoarseFeatures, coarse_confidence_rows
from nacmosaic.match.manifest import ModelManifest, write_model_manifest
from training.checkpoint import load_checkpoint
from training.model import COARSE_STRIDE, FINE_STRIDE, FINE_WINDOW, LoFTRMatcher, coarse_matches, config_summary

log = logging.getLogger(__name__)

#: ONNX opset the graphs are exported with (recorded in the manifest)
OPSET = 17
#: the graphs' input and output names, recorded in the manifest's graph entries
COARSE_INPUTS = ["image0", "image1"]
COARSE_OUTPUTS = ["feat_c0", "feat_c1", "feat_f0", "feat_f1"]
FINE_INPUTS = ["feat_f0", "feat_f1", "b_ids", "i_ids", "j_ids"]
FINE_OUTPUTS = ["expec_f"]
#: the smallest tracing sample side, in coarse cells: room for matches away from the border
MIN_TRACE_CELLS = 4
#: the manifest's plain-words statement of the coordinate convention
COORDINATES = ("point0 = coarse_stride*(i % w_c, i // w_c); point1 = coarse_stride*(j % w_c, j // w_c) "
               "+ (dx, dy)*(fine_window//2)*fine_stride; (x, y) pixels, (0, 0) = centre of top-left pixel")


class _Coarse(nn.Module):
    def __init__(self, model: LoFTRMatcher):
        super().__init__()
        self.model = model

    def forward(self, image0, image1):
        return self.model.forward_coarse_features(image0, image1)


class _Fine(nn.Module):
    def __init__(self, model: LoFTRMatcher):
        super().__init__()
        self.model = model

    def forward(self, feat_f0, feat_f1, b_ids, i_ids, j_ids):
        return self.model.forward_fine(feat_f0, feat_f1, b_ids, i_ids, j_ids)


def output_paths(out_path: str | os.PathLike) -> dict[str, Path]:
    """``model.onnx`` or ``model`` -> model.coarse.onnx, model.fine.onnx, model.json."""
    p = Path(out_path)
    stem = p.with_suffix("") if p.suffix.lower() == ".onnx" else p
    return {"coarse": stem.with_name(stem.name + ".coarse.onnx"), "fine": stem.with_name(stem.name + ".fine.onnx"),
            "sidecar": stem.with_name(stem.name + ".json")}


def tracing_sample(height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A textured, translated sample pair, so that the trace sees real matches."""
    g = torch.Generator().manual_seed(0)
    base = torch.rand(1, 1, height // 4 + 4, width // 4 + 4, generator=g)
    big = torch.nn.functional.interpolate(base, scale_factor=4, mode="bilinear", align_corners=False)
    return big[..., :height, :width].contiguous(), big[..., 8:height + 8, 5:width + 5].contiguous()


@torch.no_grad()
def torch_reference(model: LoFTRMatcher, image0: torch.Tensor, image1: torch.Tensor) -> dict[str, torch.Tensor]:
    """The torch outputs the two graphs must reproduce on one pair (model in eval mode): coarse
    features ``fc0``/``fc1``, confidence ``conf``, fine features ``ff0``/``ff1``, every mutual
    nearest neighbour (``b``, ``i``, ``j``; no threshold, no border) and its fine offsets ``expec``."""
    hc, wc = image0.shape[2] // COARSE_STRIDE, image0.shape[3] // COARSE_STRIDE
    fc0, fc1, ff0, ff1 = model.forward_coarse_features(image0, image1)
    conf = model.coarse_confidence(fc0, fc1)
    b, i, j, _ = coarse_matches(conf, hc, wc, 0.0, 0)
    expec = model.forward_fine(ff0, ff1, b, i, j)
    return {"image0": image0, "image1": image1, "conf": conf, "fc0": fc0, "fc1": fc1, "ff0": ff0, "ff1": ff1,
            "b": b, "i": i, "j": j, "expec": expec}


def onnx_parity(ref: dict[str, torch.Tensor], coarse_path: Path, fine_path: Path,
                temperature: float) -> dict[str, float]:
    """Largest |ONNX - torch| per output: coarse features, the confidence recomputed from the ONNX
    features in numpy (as the app does), fine features, and fine offsets (the fine graph fed the
    torch fine features, so each graph is checked on its own). ``ref`` from :func:`torch_reference`."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    sc = ort.InferenceSession(str(coarse_path), opts, providers=["CPUExecutionProvider"])
    sf = ort.InferenceSession(str(fine_path), opts, providers=["CPUExecutionProvider"])
    o_c0, o_c1, o_f0, o_f1 = sc.run(None, {"image0": ref["image0"].numpy(), "image1": ref["image1"].numpy()})
    o_conf = coarse_confidence_rows(CoarseFeatures(o_c0[0], o_c1[0], temperature))
    (o_exp,) = sf.run(None, {"feat_f0": ref["ff0"].numpy(), "feat_f1": ref["ff1"].numpy(), "b_ids": ref["b"].numpy(),
                             "i_ids": ref["i"].numpy(), "j_ids": ref["j"].numpy()})
    return {"feat_c": float(max(np.abs(o_c0 - ref["fc0"].numpy()).max(), np.abs(o_c1 - ref["fc1"].numpy()).max())),
            "conf": float(np.abs(o_conf - ref["conf"][0].numpy()).max()),
            "feat_f": float(np.abs(o_f0 - ref["ff0"].numpy()).max()),
            "expec_f": float(np.abs(o_exp - ref["expec"].numpy()).max())}


def _export(module: nn.Module, args: tuple, path: Path, input_names, output_names, dynamic_axes) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings about shape arithmetic are expected
        torch.onnx.export(module, args, str(path), input_names=input_names, output_names=output_names,
                          dynamic_axes=dynamic_axes, opset_version=OPSET, dynamo=False, do_constant_folding=True)


def export_onnx(checkpoint_or_model: str | os.PathLike | LoFTRMatcher, out_path: str | os.PathLike,
                height: int = 480, width: int = 640, overwrite: bool = False) -> dict[str, Any]:
    """Export to ``<stem>.coarse.onnx``, ``<stem>.fine.onnx`` and ``<stem>.json`` (see the module
    docstring). ``height``/``width`` (pixels, multiples of 8) size the tracing sample; the graphs
    accept other sizes. Returns the manifest as written (its JSON keys) plus the three paths."""
    for name, side in (("height", height), ("width", width)):
        if side % COARSE_STRIDE or side < MIN_TRACE_CELLS * COARSE_STRIDE:
            raise ParameterError(name, f"{side}: must be a multiple of {COARSE_STRIDE}, at least "
                                 f"{MIN_TRACE_CELLS * COARSE_STRIDE}")
    paths = output_paths(out_path)
    source: dict[str, Any] = {}
    if isinstance(checkpoint_or_model, LoFTRMatcher):
        model = checkpoint_or_model
    else:
        for p in paths.values():
            check_output_path(p, [checkpoint_or_model], overwrite)
        model, data = load_checkpoint(checkpoint_or_model)
        source = {"checkpoint": Path(checkpoint_or_model).name, "step": int(data.get("step", 0))}
    for p in paths.values():
        check_output_path(p, [], overwrite)
    was_training = model.training
    model = model.cpu().eval()
    im0, im1 = tracing_sample(height, width)
    try:
        ref = torch_reference(model, im0, im1)
        if ref["b"].numel() < 2:
            raise ModelError("export: the tracing sample produced fewer than 2 coarse matches")
        _trace_graphs(model, ref, paths)
    finally:
        # the exporter switches the module's mode: restore it
        model.train(was_training)
    temperature = float(model.config["match"]["temperature"])
    diff = onnx_parity(ref, paths["coarse"], paths["fine"], temperature)
    manifest = _write_manifest(model, paths, temperature, {
        "opset": OPSET, "trace_size": [height, width], "parity_max_abs_diff": diff, "source": source})
    log.info("exported %s (parity: %s)", paths["sidecar"], diff)
    return {**manifest.meta, "config": manifest.config,
            **{role: str(paths[role]) for role in ("coarse", "fine", "sidecar")}}


def _trace_graphs(model: LoFTRMatcher, ref: dict[str, torch.Tensor], paths: dict[str, Path]) -> None:
    """Trace the coarse and fine graphs on the sample of :func:`torch_reference` (dynamic image
    sizes and match counts)."""
    with atomic_output(paths["coarse"]) as tmp:
        _export(_Coarse(model), (ref["image0"], ref["image1"]), tmp, COARSE_INPUTS, COARSE_OUTPUTS,
                {"image0": {2: "height", 3: "width"}, "image1": {2: "height", 3: "width"},
                 "feat_c0": {1: "cells0"}, "feat_c1": {1: "cells1"}, "feat_f0": {2: "fine_h", 3: "fine_w"},
                 "feat_f1": {2: "fine_h", 3: "fine_w"}})
    with atomic_output(paths["fine"]) as tmp:
        _export(_Fine(model), (ref["ff0"], ref["ff1"], ref["b"], ref["i"], ref["j"]), tmp, FINE_INPUTS,
                FINE_OUTPUTS, {"feat_f0": {2: "fine_h", 3: "fine_w"}, "feat_f1": {2: "fine_h", 3: "fine_w"},
                               "b_ids": {0: "matches"}, "i_ids": {0: "matches"}, "j_ids": {0: "matches"},
                               "expec_f": {0: "matches"}})


def _write_manifest(model: LoFTRMatcher, paths: dict[str, Path], temperature: float,
                    provenance: dict) -> ModelManifest:
    """The manifest of the two traced graphs (:func:`~nacmosaic.match.manifest.write_model_manifest`),
    with the model's config and ``provenance`` (opset, trace size, parity, source checkpoint)."""
    summary = config_summary(model)
    return write_model_manifest(
        paths["sidecar"], paths["coarse"], paths["fine"], name=model.config_name, config=summary["config"],
        coarse_temperature=temperature, coarse_stride=COARSE_STRIDE, fine_stride=FINE_STRIDE,
        fine_window=FINE_WINDOW, coarse_offset=float(model.coarse_offset),
        threshold=float(model.config["match"]["thr"]), border_rm=int(model.config["match"]["border_rm"]),
        graph_io={"coarse": {"inputs": COARSE_INPUTS, "outputs": COARSE_OUTPUTS},
                  "fine": {"inputs": FINE_INPUTS, "outputs": FINE_OUTPUTS}},
        meta={"config_name": model.config_name, "parameters": summary["parameters"],
              "coordinates": COORDINATES, **provenance})
