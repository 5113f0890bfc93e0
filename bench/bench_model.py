"""Benchmark the LoFTR configs on this CPU: parameters, forward GFLOP and seconds per 640 x 480
pair (coarse + fine inference), and seconds per training step (forward + backward + Adam) at a
training crop size.

    python bench/bench_model.py [--configs lite,full] [--threads 2] [--crop 256] [--batch 4] [--repeat 3]

Numbers vary with the load on the machine (shared cores); compare configs within one run.
"""

from __future__ import annotations

import argparse
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from training.losses import LossConfig, loftr_loss
from training.model import build_model, count_parameters
from training.supervision import coarse_targets, fine_targets, translation_mapping

#: (height, width) of the inference pair, a typical matching tile
INFERENCE_HW = (480, 640)
#: (dx, dy) pixels between the two images of a training-step pair: not a whole number of coarse
#: cells, so the fine stage has work to do
TRAIN_SHIFT_PX = (13.0, -7.0)


def _pair(b: int, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return torch.rand(b, 1, h, w, generator=g), torch.rand(b, 1, h, w, generator=g)


def bench_inference(name: str, repeat: int) -> None:
    model = build_model(name).eval()
    im0, im1 = _pair(1, *INFERENCE_HW)
    with torch.no_grad():
        with FlopCounterMode(display=False) as fc:
            model.forward_coarse(im0, im1)
        gflop = fc.get_total_flops() / 1e9
        model(im0, im1, threshold=0.0)  # warm-up
        times = []
        for _ in range(repeat):
            t = time.perf_counter()
            out = model(im0, im1, threshold=0.0)
            times.append(time.perf_counter() - t)
    size = f"{INFERENCE_HW[1]}x{INFERENCE_HW[0]}"
    print(f"{name}: params {count_parameters(model) / 1e6:.3f} M, coarse-stage {gflop:.1f} GFLOP/pair {size}, "
          f"inference {min(times):.3f} s/pair (min of {repeat}; {len(out['points0'])} matches)")


def bench_train_step(name: str, crop: int, batch: int, repeat: int) -> None:
    model = build_model(name).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    im0, im1 = _pair(batch, crop, crop)
    shift = torch.tensor([TRAIN_SHIFT_PX]).repeat(batch, 1)
    mapping = translation_mapping(shift)
    valid = torch.ones(batch, crop, crop, dtype=torch.bool)
    cfg = LossConfig()
    times = []
    for k in range(repeat + 1):
        t = time.perf_counter()
        conf, ff0, ff1 = model.forward_coarse(im0, im1)
        gt = coarse_targets(mapping, (crop, crop), valid, valid)
        b, i, j, offs = fine_targets(gt, max_matches=cfg.max_fine_matches, generator=torch.Generator().manual_seed(k))
        expec = model.forward_fine(ff0, ff1, b, i, j)
        loss, _ = loftr_loss(conf, gt.matrix, expec, offs, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if k:
            times.append(time.perf_counter() - t)
    print(f"{name}: train step {min(times):.3f} s (batch {batch} pairs of {crop}x{crop}, min of {repeat})")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--configs", default="lite,full")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--crop", type=int, default=256)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-train", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    for name in args.configs.split(","):
        bench_inference(name, args.repeat)
        if not args.no_train and name != "full":
            bench_train_step(name, args.crop, args.batch, args.repeat)


if __name__ == "__main__":
    main()
