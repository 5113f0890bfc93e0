"""CLI commands of the refinement stage: ``train-refine`` (train the full-resolution refinement
network on patches of rendered maps) and ``export-refine`` (attach it to an exported model). Both
need the training extras (torch) and import them inside the command."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from nacmosaic.cli.train import _parse_seeds
from nacmosaic.match.options import (
    DEFAULT_REFINE_ITERATIONS,
    DEFAULT_REFINE_MAX_CORRECTION_PX,
    DEFAULT_REFINE_MAX_SCALE_PX,
)


def train_refine_cmd(
    out: Path = typer.Option(..., "--out", help="Run directory (last.pt, log.csv, val.csv)."),
    steps: int = typer.Option(12000, "--steps", help="Total optimisation steps."),
    regions: int = typer.Option(8, "--regions", help="Map regions per step."),
    per_region: int = typer.Option(64, "--per-region", help="Patches per region."),
    lr: float = typer.Option(2e-3, "--lr", help="Peak learning rate (warm-up then cosine)."),
    warmup: int = typer.Option(200, "--warmup", help="Linear LR warm-up steps."),
    time_budget_min: Optional[float] = typer.Option(None, "--time-budget", help="Stop (resumably) after "
                                                    "this many wall minutes."),
    val_every: int = typer.Option(500, "--val-every", help="Steps between validations."),
    checkpoint_every: int = typer.Option(250, "--ckpt-every", help="Steps between checkpoints."),
    train_seeds: str = typer.Option(",".join(str(s) for s in range(1, 13)), "--train-seeds",
                                    help="Procedural DEM seeds of the pool."),
    val_seed: int = typer.Option(1000, "--val-seed", help="Unseen procedural DEM seed for validation."),
    cache_dir: Optional[Path] = typer.Option(None, "--cache-dir", help="Keep rendered maps here between runs."),
    seed: int = typer.Option(0, "--seed", help="Random seed of the patch draws."),
    threads: int = typer.Option(2, "--threads", help="Torch CPU threads."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from last.pt."),
) -> None:
    """Train the full-resolution refinement stage on patches of rendered maps."""
    from training.refine_train import RefineTrainConfig, train_refine

    cfg = RefineTrainConfig(out=str(out), train_seeds=_parse_seeds(train_seeds), val_seed=val_seed, steps=steps,
                            regions=regions, per_region=per_region, lr=lr, warmup=warmup,
                            time_budget_min=time_budget_min, checkpoint_every=checkpoint_every,
                            val_every=val_every, seed=seed, threads=threads,
                            cache_dir=str(cache_dir) if cache_dir else None)
    summary = train_refine(cfg, resume=resume)
    typer.echo(f"stopped at step {summary['step']}; checkpoint {out / 'last.pt'}")


def export_refine_cmd(
    checkpoint: Path = typer.Argument(..., help="Refinement checkpoint (train-refine's last.pt)."),
    model: Path = typer.Option(..., "--model", help="Manifest (.json) of the exported LoFTR model to attach it to."),
    max_scale_px: float = typer.Option(DEFAULT_REFINE_MAX_SCALE_PX, "--max-scale", help="Take a correction only where "
                                       "the network's Laplace scale is at most this (px)."),
    max_correction_px: float = typer.Option(DEFAULT_REFINE_MAX_CORRECTION_PX, "--max-correction",
                                            help="Ignore corrections longer than this (px)."),
    iterations: int = typer.Option(DEFAULT_REFINE_ITERATIONS, "--iterations", help="Refinement passes per match."),
) -> None:
    """Export the refinement stage to ONNX next to a model's manifest and record it there."""
    from training.refine_export import attach_refine

    graph = attach_refine(checkpoint, model, max_scale_px, max_correction_px, iterations)
    typer.echo(f"wrote {graph} and updated {model}")


def register(app: typer.Typer) -> None:
    """Add this group's commands to the root app."""
    app.command("train-refine")(train_refine_cmd)
    app.command("export-refine")(export_refine_cmd)
