"""A torch LoFTR checkpoint behind the application's LoFTR glue, so ``ckpt:PATH`` specs match exactly
as the exported ONNX model would."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from nacmosaic.match.dual_softmax import CoarseFeatures
from nacmosaic.match.loftr import LoftrPipeline
from nacmosaic.match.options import LoftrOptions


class TorchLoftrMatcher(LoftrPipeline):
    """A torch :class:`training.model.LoFTRMatcher` (e.g. from ``ckpt:PATH``) behind the same glue
    as the ONNX matcher: identical resizing, padding, coarse selection and coordinates.
    ``options``: the matching settings (a None threshold or border: the model config's)."""

    def __init__(self, model, options: LoftrOptions = LoftrOptions(), device: str = "cpu",
                 name: str = "torch") -> None:
        from training.model import COARSE_STRIDE, FINE_STRIDE, FINE_WINDOW

        match_cfg = model.config["match"]
        self.coarse_stride, self.fine_stride, self.fine_window = COARSE_STRIDE, FINE_STRIDE, FINE_WINDOW
        # official LoFTR weights put pixel centres at +0.5 (offset -0.5); ours at 0
        self.coarse_offset = float(getattr(model, "coarse_offset", 0.0))
        super().__init__(options, match_cfg["thr"], match_cfg["border_rm"])
        self.device = torch.device(device)
        self.model = model.eval().to(self.device)
        self.name = name

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, options: LoftrOptions = LoftrOptions(),
                        device: str = "cpu") -> "TorchLoftrMatcher":
        """The matcher of a torch checkpoint file, named ``ckpt:STEM``."""
        from training.checkpoint import load_checkpoint

        model, _ = load_checkpoint(path)
        return cls(model, options, device, name=f"ckpt:{Path(path).stem}")

    @torch.inference_mode()
    def _run_coarse(self, t0, t1):
        c0, c1, f0, f1 = self.model.forward_coarse_features(torch.from_numpy(t0).to(self.device),
                                                            torch.from_numpy(t1).to(self.device))
        # the glue's chunked dual softmax replaces the model's full L x L confidence matrix
        coarse = CoarseFeatures(c0[0].float().cpu().numpy(), c1[0].float().cpu().numpy(),
                                float(self.model.config["match"]["temperature"]))
        return coarse, (f0, f1)

    @torch.inference_mode()
    def _run_fine(self, state, i_ids, j_ids):
        f0, f1 = state
        i = torch.from_numpy(i_ids).to(self.device)
        j = torch.from_numpy(j_ids).to(self.device)
        return self.model.forward_fine(f0, f1, torch.zeros_like(i), i, j).float().cpu().numpy()

    def _swap_state(self, state):
        return state[1], state[0]
