"""Export the refinement stage to ONNX and attach it to an exported LoFTR model's manifest
(``nacmosaic export-refine CHECKPOINT --model MODEL.json``).

The graph holds the patch normalisation, so the app feeds raw working-image patches: input
``patches`` (M, 2, P, P) float32, output ``refine`` (M, 3) = (dx, dy) px and log_b (see
:mod:`nacmosaic.match.refine`). The manifest gains a ``refine`` entry (file, sha256, patch side,
acceptance settings); the coarse and fine graphs are untouched.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from nacbase.atomic import atomic_output
from nacbase.errors import ModelError
from nacmosaic.match.manifest import add_refine_graph, read_model_manifest
from nacmosaic.match.refine import DEFAULT_ITERATIONS, DEFAULT_MAX_CORRECTION_PX, DEFAULT_MAX_SCALE_PX
from training.refine_model import RefineNet, normalise_patches
from training.refine_train import load_refine_checkpoint

#: ONNX opset of the export (as the LoFTR graphs)
OPSET = 17
#: largest |ONNX - torch| accepted on the parity sample (px and log px)
PARITY_TOL = 1e-4


class _NormalisedRefine(nn.Module):
    def __init__(self, net: RefineNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        return self.net(normalise_patches(patches))


def export_refine_graph(model: RefineNet, path: Path) -> float:
    """Write the graph to ``path`` atomically; return the largest |ONNX - torch| on a random sample."""
    import onnxruntime as ort

    wrapped = _NormalisedRefine(model.eval()).eval()
    sample = torch.rand(7, 2, model.patch, model.patch, generator=torch.Generator().manual_seed(0))
    with atomic_output(path, suffix=".onnx") as tmp:
        torch.onnx.export(wrapped, (sample,), str(tmp), input_names=["patches"], output_names=["refine"],
                          dynamic_axes={"patches": {0: "M"}, "refine": {0: "M"}}, opset_version=OPSET,
                          dynamo=False)
        session = ort.InferenceSession(str(tmp), providers=["CPUExecutionProvider"])
        onnx_out = session.run(None, {"patches": sample.numpy()})[0]
    with torch.no_grad():
        torch_out = wrapped(sample).numpy()
    diff = float(np.max(np.abs(onnx_out - torch_out)))
    if diff > PARITY_TOL:
        path.unlink(missing_ok=True)
        raise ModelError(f"{path}: ONNX refinement graph differs from torch by {diff:.2e} (limit {PARITY_TOL:.0e})")
    return diff


def attach_refine(checkpoint: str | Path, manifest: str | Path, max_scale_px: float = DEFAULT_MAX_SCALE_PX,
                  max_correction_px: float = DEFAULT_MAX_CORRECTION_PX, iterations: int = DEFAULT_ITERATIONS) -> Path:
    """Export ``checkpoint``'s refinement stage next to ``manifest`` as ``<stem>.refine.onnx`` and
    record it in the manifest (rewritten atomically). Returns the graph's path."""
    manifest = Path(manifest)
    read_model_manifest(manifest)  # a readable LoFTR manifest, or ModelError
    model, ckpt = load_refine_checkpoint(checkpoint)
    graph = manifest.with_name(f"{manifest.stem}.refine.onnx")
    diff = export_refine_graph(model, graph)
    settings = {"inputs": ["patches"], "outputs": ["refine"], "patch": model.patch,
                "max_scale_px": float(max_scale_px), "max_correction_px": float(max_correction_px),
                "iterations": int(iterations), "parity_max_abs_diff": diff,
                "source": {"checkpoint": Path(checkpoint).name, "step": int(ckpt.get("step", 0))}}
    add_refine_graph(manifest, graph, settings).verify()
    return graph
