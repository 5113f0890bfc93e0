"""Rebuild a trainable torch model from an exported ONNX model (the two graphs + manifest), so the
shipped weights can be fine-tuned further (``train-synth --init bundled`` or ``--init model.json``).

The export loses two things, and this module puts them back:

- Parameter names. The tracer keeps ``model.<name>`` for some initialisers and gives others
  anonymous ``onnx::...`` names; the node that reads them still carries the module scope
  (``/backbone/layer2/layer2.0/conv1/Conv`` -> ``backbone.layer2.0.conv1``). Linear layers
  appear as ``MatMul`` with the transposed weight.
- BatchNorm. In eval mode a convolution followed by BatchNorm is folded into one convolution with
  a bias: ``W_f = W gamma / sigma``, ``b_f = beta - mu gamma / sigma``. The split cannot be undone,
  but any split with the same ``W_f``, ``b_f`` gives the same eval-mode network. We keep
  ``W = W_f`` and choose the BatchNorm so that it also behaves in training mode: its running mean
  and variance are the measured statistics ``m``, ``v`` of ``W_f x`` over calibration images
  (training crops), ``gamma = sqrt(v + eps)`` and ``beta = b_f + m``. BatchNorms the export kept
  as nodes are re-centred on their measured input statistics the same way (gamma and beta absorb
  the change). Eval output is unchanged exactly; in training mode the batch statistics are close
  to ``m``, ``v``, so the first steps start from (nearly) the shipped network instead of a
  renormalised one.

:func:`model_from_onnx` checks the rebuilt model against ONNX Runtime on a sample pair and raises
:class:`ModelError` when they differ, so a graph this importer misreads never trains silently.
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from nacbase.errors import ModelError
from nacmosaic.match.manifest import find_model_manifest, read_model_manifest
from training.export import onnx_parity, torch_reference, tracing_sample
from training.model import MODEL_CONFIGS, LoFTRMatcher, build_model

log = logging.getLogger(__name__)

#: ``--init`` value that names the model bundled with the package
BUNDLED = "bundled"
#: largest |torch - ONNX| accepted on the sample pair (any output of :func:`onnx_parity`)
PARITY_TOLERANCE = 1e-3

_NAMED_PREFIX = "model."
#: side of the blank image run through the backbone to see which BatchNorm reads which convolution
#: (any size that survives every stride-2 stage)
_PROBE_SIDE = 32
#: calibration images per backbone pass while the BatchNorm statistics are measured (bounds memory)
_CALIBRATION_BATCH = 2
#: (height, width) of the sample pair the rebuilt model is checked on against ONNX Runtime: big
#: enough to give coarse matches for the fine graph, small enough to be quick
_PARITY_SAMPLE_HW = (96, 128)


def is_onnx_init(init: str | os.PathLike | None) -> bool:
    """Whether an ``--init`` value names an exported model rather than a torch checkpoint."""
    if init is None:
        return False
    if str(init) == BUNDLED:
        return True
    p = Path(init)
    return p.suffix.lower() in (".json", ".onnx") or p.is_dir()


def _module_path(node_name: str, names: dict[str, nn.Module]) -> str | None:
    """``/backbone/layer2/layer2.0/conv1/Conv`` -> ``backbone.layer2.0.conv1`` if that module exists.

    A Sequential child's scope repeats its parent's name (``layer2/layer2.0``); a ModuleList child
    has no parent scope (``loftr_coarse/layers.0``); a module called twice gets ``_1`` appended."""
    parts: list[str] = []
    for seg in node_name.strip("/").split("/")[:-1]:
        if parts and seg.startswith(parts[-1] + "."):
            parts.append(seg[len(parts[-1]) + 1:])
        else:
            parts.append(seg)
    candidates = [".".join(parts)]
    if parts:
        candidates.append(".".join([*parts[:-1], re.sub(r"_\d+$", "", parts[-1])]))
    for cand in candidates:
        if cand in names:
            return cand
    # a grandchild called directly from the top module is scoped by its own name only
    # (``/down_proj`` for ``fine_preprocess.down_proj``): accept a unique suffix match
    for cand in candidates:
        hits = [n for n in names if n.endswith("." + cand)]
        if len(hits) == 1:
            return hits[0]
    return None


@torch.no_grad()
def _batchnorm_after(model: LoFTRMatcher, convs: list[str]) -> dict[str, str]:
    """``{conv path: path of the BatchNorm that reads that convolution's output}``, found by running
    the backbone once: module registration order does not follow the data flow (BasicBlock
    registers conv1, conv2, bn1, bn2)."""
    mods = dict(model.named_modules())
    outputs: dict[int, tuple[Tensor, str]] = {}
    found: dict[str, str] = {}
    handles = []
    for path in convs:
        def keep(_m, _i, out, path=path):
            outputs[id(out)] = (out, path)
        handles.append(mods[path].register_forward_hook(keep))
    for path, mod in mods.items():
        if isinstance(mod, nn.BatchNorm2d):
            def match(_m, inputs, path=path):
                hit = outputs.get(id(inputs[0]))
                if hit is not None and hit[0] is inputs[0]:
                    found.setdefault(hit[1], path)
            handles.append(mod.register_forward_pre_hook(match))
    was_training = model.training
    model.eval()
    try:
        model.backbone(torch.zeros(1, 1, _PROBE_SIDE, _PROBE_SIDE))
    finally:
        model.train(was_training)
        for h in handles:
            h.remove()
    missing = [c for c in convs if c not in found]
    if missing:
        raise ModelError(f"convolution {missing[0]} has a folded bias but no BatchNorm reads its output")
    return found


def _graph_tensors(path: Path, model: nn.Module) -> tuple[dict[str, np.ndarray], dict[str, tuple[np.ndarray, np.ndarray]]]:
    """Parameters read from one graph: ``{state key: array}`` and ``{conv path: (W_f, b_f)}`` for
    convolutions whose bias comes from a folded BatchNorm."""
    import onnx
    from onnx import numpy_helper

    graph = onnx.load(str(path)).graph
    inits = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    state = model.state_dict()
    mods = dict(model.named_modules())
    params: dict[str, np.ndarray] = {}
    folded: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def put(key: str, value: np.ndarray) -> None:
        if key not in state or tuple(state[key].shape) != value.shape:
            raise ModelError(f"{path}: initialiser for {key} does not fit the model config")
        if key in params and not np.array_equal(params[key], value):
            raise ModelError(f"{path}: two different initialisers for {key}")
        params[key] = value

    for name, value in inits.items():
        if name.startswith(_NAMED_PREFIX) and name[len(_NAMED_PREFIX):] in state:
            put(name[len(_NAMED_PREFIX):], value)
    for node in graph.node:
        anon = [i for i in node.input if i in inits and not i.startswith(_NAMED_PREFIX)]
        if not anon or node.op_type not in ("Conv", "MatMul"):
            continue
        where = _module_path(node.name, mods)
        if where is None:
            raise ModelError(f"{path}: node {node.name} matches no module of the model config")
        mod = mods[where]
        if node.op_type == "MatMul" and isinstance(mod, nn.Linear):
            put(f"{where}.weight", inits[anon[0]].T.copy())
        elif node.op_type == "Conv" and isinstance(mod, nn.Conv2d):
            weight = inits[node.input[1]]
            bias = inits.get(node.input[2]) if len(node.input) > 2 else None
            if mod.bias is not None or bias is None:
                put(f"{where}.weight", weight)
                if bias is not None:
                    put(f"{where}.bias", bias)
            else:
                folded[where] = (weight, bias)
        else:
            raise ModelError(f"{path}: node {node.name} ({node.op_type}) does not fit module {where}")
    return params, folded


@torch.no_grad()
def _calibrate_batchnorm(model: LoFTRMatcher, folded: dict[str, tuple[np.ndarray, np.ndarray]],
                         images: Tensor | None) -> None:
    """Split each folded convolution into conv + BatchNorm, then re-centre every BatchNorm on the
    statistics of its input over ``images`` (N, 1, H, W) float32 [0, 1] (see the module docstring).
    ``images`` None stops after the split: identity BatchNorms carrying the folded bias, the exact
    eval-mode network (inference only)."""
    mods = dict(model.named_modules())
    bn_of = _batchnorm_after(model, list(folded))
    for conv_path, (weight, bias) in folded.items():
        conv, bn = mods[conv_path], mods[bn_of[conv_path]]
        conv.weight.copy_(torch.from_numpy(np.array(weight)))
        # identity BatchNorm carrying the folded bias: the exact eval-mode network
        bn.running_mean.zero_()
        bn.running_var.fill_(1.0 - bn.eps)
        bn.weight.fill_(1.0)
        bn.bias.copy_(torch.from_numpy(np.array(bias)))
    if images is None:
        return
    norms = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
    sums = {id(m): [0.0, 0.0, 0] for m in norms}

    def hook(bn, inputs):
        x = inputs[0].double()
        acc = sums[id(bn)]
        acc[0] = acc[0] + x.sum(dim=(0, 2, 3))
        acc[1] = acc[1] + (x * x).sum(dim=(0, 2, 3))
        acc[2] += x.numel() // x.shape[1]

    handles = [m.register_forward_pre_hook(hook) for m in norms]
    model.eval()
    try:
        for k in range(0, images.shape[0], _CALIBRATION_BATCH):
            model.backbone(images[k:k + _CALIBRATION_BATCH])
    finally:
        for h in handles:
            h.remove()
    for bn in norms:
        total, total_sq, count = sums[id(bn)]
        if count == 0:
            continue
        mean = total / count
        var = (total_sq / count - mean * mean).clamp_min(0.0)
        # same eval-mode function, running statistics = measured ones:
        # gamma' (x - m) / s' + beta' == gamma (x - mu) / s + beta
        old_sd = torch.sqrt(bn.running_var.double() + bn.eps)
        new_sd = torch.sqrt(var + bn.eps)
        gamma = bn.weight.double()
        bn.bias.copy_((bn.bias.double() + gamma * (mean - bn.running_mean.double()) / old_sd).float())
        bn.weight.copy_((gamma * new_sd / old_sd).float())
        bn.running_mean.copy_(mean.float())
        bn.running_var.copy_(var.float())


def model_from_onnx(init: str | os.PathLike, calibration: Tensor | None, expect_config: str | None = None) -> LoFTRMatcher:
    """A torch model (eval mode) with the weights of an exported model.

    ``init``: :data:`BUNDLED`, a manifest (``*.json``), one of its graphs or a folder holding one.
    ``calibration``: (N, 1, H, W) float32 [0, 1] training-like images for the BatchNorm statistics,
    or None for inference only (``nacmosaic explain``): the eval-mode network is exact either way,
    and None skips the backbone passes, but its BatchNorms are identities that training mode would
    replace by batch statistics, so a model meant for training needs calibration images.
    ``expect_config``: a config name the manifest's config must equal (checked before any work).
    Raises :class:`ModelError` if the graphs do not fit their config, the config is not
    ``expect_config``, or the rebuilt model differs from ONNX Runtime by more than
    :data:`PARITY_TOLERANCE`.
    """
    manifest = read_model_manifest(find_model_manifest(None if str(init) == BUNDLED else init))
    manifest.verify()
    if not manifest.config:
        raise ModelError(f"{manifest.path}: manifest holds no model config to rebuild the network from")
    if expect_config is not None and MODEL_CONFIGS.get(expect_config) != manifest.config:
        raise ModelError(f"{manifest.path}: exported model config {manifest.name!r} does not match the "
                         f"requested config {expect_config!r}")
    try:
        model = build_model(manifest.config)
    except (ModelError, KeyError, TypeError, ValueError) as err:
        raise ModelError(f"{manifest.path}: cannot build its model config ({err})") from None
    model.config_name = manifest.name
    model.coarse_offset = manifest.coarse_offset
    params: dict[str, np.ndarray] = {}
    folded: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for graph in (manifest.coarse, manifest.fine):
        p, f = _graph_tensors(graph, model)
        params.update(p)
        folded.update(f)
    state = model.state_dict()
    with torch.no_grad():
        for key, value in params.items():
            state[key].copy_(torch.from_numpy(np.array(value)))
    _calibrate_batchnorm(model, folded, calibration)
    model.eval()
    ref = torch_reference(model, *tracing_sample(*_PARITY_SAMPLE_HW))
    if ref["b"].numel() == 0:
        raise ModelError(f"{manifest.path}: the parity sample gave no coarse matches to check the fine graph")
    parity = onnx_parity(ref, manifest.coarse, manifest.fine, float(model.config["match"]["temperature"]))
    diff = max(parity.values())
    if diff > PARITY_TOLERANCE:
        raise ModelError(f"{manifest.path}: rebuilt torch model differs from the ONNX graphs by {diff:.2g} "
                         f"(tolerance {PARITY_TOLERANCE:g})")
    log.info("%s: rebuilt %s from ONNX (%d tensors, %d folded BatchNorms re-split), parity %.1g",
             manifest.path, manifest.name, len(params), len(folded), diff)
    return model
