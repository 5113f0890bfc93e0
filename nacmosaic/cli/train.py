"""CLI commands for the train stage (registered by :mod:`nacmosaic.cli`): ``train-synth`` and
``export``. Both need the training extras (torch, kornia) and import them inside the command."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from nacbase.errors import InputError


def _parse_seeds(text: str) -> tuple[int, ...]:
    try:
        seeds = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise InputError(f"--train-seeds {text!r}: expected comma-separated integers") from None
    if not seeds:
        raise InputError("--train-seeds: need at least one seed")
    return seeds


def _path_text(path: Optional[Path]) -> Optional[str]:
    return str(path) if path else None


def train_synth_cmd(
    out: Path = typer.Option(..., "--out", help="Run directory (checkpoints, log.csv, val.csv)."),
    data: Optional[Path] = typer.Option(None, "--data", help="Train on a synth pair dataset directory."),
    dem: Optional[Path] = typer.Option(None, "--dem", help="Train on renders of this DEM file."),
    model: str = typer.Option("lite", "--config", help="Model config: lite, full or tiny."),
    steps: int = typer.Option(5000, "--steps", help="Total optimisation steps."),
    batch: int = typer.Option(4, "--batch", help="Pairs per step."),
    lr: float = typer.Option(1e-3, "--lr", help="Peak learning rate (warm-up then cosine)."),
    init: Optional[Path] = typer.Option(None, "--init", help="Start from this checkpoint (ours or official "
                                        "LoFTR for --config full), an exported model (its .json "
                                        "manifest or .onnx graph) or 'bundled' (the shipped weights)."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from last.pt."),
    seed: int = typer.Option(0, "--seed", help="Random seed (batches, augmentation, init)."),
    crop: int = typer.Option(256, "--crop", help="Training crop side in pixels (multiple of 8)."),
    threads: int = typer.Option(2, "--threads", help="Torch CPU threads."),
    warmup: int = typer.Option(200, "--warmup", help="Linear LR warm-up steps."),
    val_every: int = typer.Option(250, "--val-every", help="Steps between validations."),
    ckpt_every: int = typer.Option(500, "--ckpt-every", help="Steps between checkpoints."),
    ckpt_minutes: float = typer.Option(4.0, "--ckpt-minutes", help="Also checkpoint after this many minutes."),
    max_minutes: Optional[float] = typer.Option(None, "--max-minutes", help="Stop (resumably) after this long."),
    time_budget_min: Optional[float] = typer.Option(None, "--time-budget", help="Wall minutes for the whole run: "
                                                    "LR schedule and curriculum end when it is spent."),
    fine_start: int = typer.Option(0, "--fine-start", help="Step from which the fine loss counts."),
    fine_ce_weight: float = typer.Option(0.0, "--fine-ce-weight", help="Weight of the fine heat-map "
                                         "cross-entropy against the target's bilinear weights (0 = off)."),
    max_fine_matches: int = typer.Option(512, "--max-fine-matches", help="Ground-truth matches per batch "
                                         "sent to the fine stage (drawn at random when there are more)."),
    curriculum_steps: int = typer.Option(0, "--curriculum-steps", help="Widen the sun azimuth difference "
                                         "of pairs from 30 to 180 deg over this many steps (0 = off)."),
    hard_fraction: float = typer.Option(0.0, "--hard-fraction", help="Share of pairs drawn with sun "
                                        "azimuths at least 90 deg apart (0 = uniform draw)."),
    min_lit_fraction: float = typer.Option(0.5, "--min-lit-fraction", help="Share of a coarse cell's "
                                           "pixels that must be sunlit in both images for it to be a "
                                           "ground-truth match."),
    train_seeds: str = typer.Option("1,2,3,4", "--train-seeds", help="Procedural DEM seeds of the pool."),
    val_seed: int = typer.Option(1000, "--val-seed", help="Unseen procedural DEM seed for validation."),
    # named after the DataConfig field it sets (a square), so that an error about it names --dem-size
    dem_shape: int = typer.Option(1024, "--dem-size", help="Side of the procedural DEMs in pixels (10 m/px)."),
    val_pairs: int = typer.Option(12, "--val-pairs", help="Validation pairs (180 deg azimuth difference)."),
    val_crop: int = typer.Option(320, "--val-crop", help="Validation crop side in pixels."),
) -> None:
    """Train LoFTR on synthetic hillshade pairs generated on the fly."""
    from training.data import DataConfig
    from training.losses import LossConfig
    from training.train import train_synth
    from training.train_config import TrainConfig

    # each option is the config field of the same name (a library error names it, the CLI its flag)
    data_config = DataConfig(crop=crop, train_seeds=_parse_seeds(train_seeds), val_seed=val_seed,
                             dem_shape=(dem_shape, dem_shape))
    loss = LossConfig(fine_ce_weight=fine_ce_weight, max_fine_matches=max_fine_matches)
    cfg = TrainConfig(out=str(out), model=model, steps=steps, batch=batch, lr=lr, init=_path_text(init),
                      device=device, resume=resume, seed=seed, threads=threads, warmup=warmup, val_every=val_every,
                      ckpt_every=ckpt_every, ckpt_minutes=ckpt_minutes, max_minutes=max_minutes,
                      time_budget_min=time_budget_min, fine_start=fine_start, curriculum_steps=curriculum_steps,
                      hard_fraction=hard_fraction, min_lit_fraction=min_lit_fraction, data=_path_text(data),
                      dem=_path_text(dem), val_pairs=val_pairs, val_crop=val_crop, data_config=data_config, loss=loss)
    summary = train_synth(cfg)
    state = "interrupted" if summary.get("interrupted") else "stopped"
    typer.echo(f"{state} at step {summary['step']}; checkpoint {summary['checkpoint']}")


def export_cmd(
    checkpoint: Path = typer.Argument(..., help="Checkpoint (.pt/.ckpt, ours or official LoFTR)."),
    output: Path = typer.Option(..., "--output", "-o", help="Output stem: writes STEM.coarse.onnx, "
                                "STEM.fine.onnx and STEM.json (pass model.onnx or model)."),
    height: int = typer.Option(480, "--height", help="Sample height for tracing (multiple of 8)."),
    width: int = typer.Option(640, "--width", help="Sample width for tracing (multiple of 8)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace existing outputs."),
) -> None:
    """Export a checkpoint to ONNX: coarse and fine graphs plus a JSON sidecar."""
    from training.export import export_onnx

    info = export_onnx(checkpoint, output, height=height, width=width, overwrite=overwrite)
    typer.echo(f"wrote {info['coarse']}, {info['fine']} and {info['sidecar']}")


def register(app: typer.Typer) -> None:
    """Add this group's commands to the root app."""
    app.command("train-synth")(train_synth_cmd)
    app.command("export")(export_cmd)
