"""Checkpoints: a plain dict saved with ``torch.save`` and read with ``weights_only=True``.

Layout: ``{"format": "nacmosaic-loftr", "version": 1, "config_name", "config", "state_dict",
"optimizer" (or None), "step", "extra"}``. An official LoFTR checkpoint (``{"state_dict": ...}``
with ``matcher.``-prefixed keys, no config) loads as the ``full`` config.
"""

from __future__ import annotations

import os
import pickle
import re
import warnings
import zipfile
from pathlib import Path
from typing import Any

import torch

from nacbase.atomic import atomic_output
from nacbase.errors import ModelError, ParameterError
from training.model import MODEL_CONFIGS, LoFTRMatcher, build_model

FORMAT = "nacmosaic-loftr"
VERSION = 1
#: coarse_offset of official LoFTR weights: their reference frame puts pixel centres at +0.5
OFFICIAL_COARSE_OFFSET = -0.5
#: longest reason quoted from torch's own error text, so the message stays on one line
_REASON_CHARS = 160
#: longest excerpt of a load_state_dict mismatch quoted (its first two lines)
_MISMATCH_CHARS = 200


def save_checkpoint(path: str | os.PathLike, model: LoFTRMatcher, optimizer: torch.optim.Optimizer | None = None,
                    step: int = 0, extra: dict | None = None) -> None:
    """Write ``model`` (and optionally its optimizer state, the step and ``extra`` plain values)
    to ``path`` atomically."""
    payload = {"format": FORMAT, "version": VERSION, "config_name": model.config_name,
               "config": model.config, "state_dict": model.state_dict(),
               "optimizer": optimizer.state_dict() if optimizer is not None else None,
               "step": int(step), "extra": {"coarse_offset": float(model.coarse_offset), **(extra or {})}}
    with atomic_output(path, suffix=".tmp") as tmp:
        torch.save(payload, tmp)


def _load_problem(err: BaseException) -> str:
    """One short reason for a failed ``torch.load``, without torch's paragraphs of advice."""
    text = str(err).strip()
    unsafe = re.search(r"Unsupported global: GLOBAL (\S+)", text)
    if unsafe:
        return f"holds a Python object ({unsafe.group(1)}), not only tensors and plain values; not unpickled"
    if "WeightsUnpickler error" in text:
        return "not a PyTorch checkpoint (its contents do not unpickle)"
    if "central directory" in text or isinstance(err, (zipfile.BadZipFile, EOFError)):
        return "truncated or corrupt (incomplete zip archive)"
    first = text.splitlines()[0] if text else type(err).__name__
    return first[:_REASON_CHARS]


def read_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict:
    """The raw checkpoint dict (``weights_only=True``); :class:`ModelError` if unreadable."""
    p = Path(path)
    if not p.is_file():
        raise ModelError(f"{p}: checkpoint not found")
    try:
        with warnings.catch_warnings():
            # torch warns about pickle protocols on files it then refuses anyway; the error says why
            warnings.simplefilter("ignore", UserWarning)
            data = torch.load(p, map_location=map_location, weights_only=True)
    except (pickle.UnpicklingError, zipfile.BadZipFile, RuntimeError, EOFError, OSError, ValueError,
            AttributeError, TypeError) as err:
        raise ModelError(f"{p}: not a readable checkpoint: {_load_problem(err)}") from None
    if not isinstance(data, dict) or not isinstance(data.get("state_dict"), dict):
        raise ModelError(f"{p}: not a LoFTR checkpoint (no state_dict)")
    return data


def _strip_prefix(state: dict) -> dict:
    return {(k[len("matcher."):] if k.startswith("matcher.") else k): v for k, v in state.items()}


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu",
                    expect_config: str | dict | None = None) -> tuple[LoFTRMatcher, dict]:
    """Load a model from a checkpoint of ours or an official LoFTR one (as ``full``).

    Returns ``(model in eval mode, checkpoint dict)``. Raises :class:`ModelError` when the file is
    corrupt, its weights do not fit its config, or ``expect_config`` (a name or dict) differs.
    """
    data = read_checkpoint(path, map_location)
    if data.get("format") == FORMAT:
        config, name = data.get("config"), data.get("config_name", "custom")
        if not isinstance(config, dict):
            raise ModelError(f"{path}: checkpoint has no model config")
        offset = float(data.get("extra", {}).get("coarse_offset", 0.0))
    else:
        config, name = MODEL_CONFIGS["full"], "full"
        offset = OFFICIAL_COARSE_OFFSET
    if expect_config is not None:
        want = MODEL_CONFIGS.get(expect_config) if isinstance(expect_config, str) else expect_config
        if want is None:
            raise ParameterError("expect_config", f"{expect_config!r} is not a model config (choose from "
                                 f"{', '.join(MODEL_CONFIGS)})")
        if want != config:
            raise ModelError(f"{path}: checkpoint config {name!r} does not match the requested config "
                             f"{expect_config if isinstance(expect_config, str) else 'custom'!r}")
    model = build_model(config)
    model.config_name = name
    state = _strip_prefix(data["state_dict"])
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as err:
        first = str(err).strip().splitlines()
        detail = " ".join(x.strip() for x in first[:2])[:_MISMATCH_CHARS]
        raise ModelError(f"{path}: weights do not match config {name!r} ({detail})") from None
    model.coarse_offset = offset
    model.eval()
    return model, data


def checkpoint_info(data: dict) -> dict[str, Any]:
    """Plain summary of a checkpoint dict: config name, step, extra."""
    return {"config_name": data.get("config_name", "full"), "step": int(data.get("step", 0)),
            "extra": data.get("extra", {})}
