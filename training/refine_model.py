"""The full-resolution refinement stage: a small CNN that moves a LoFTR match by a sub-pixel
correction, from two image patches around it.

LoFTR's own fine stage places a match on a 1/2-resolution feature map with a soft-argmax over a
5 x 5 window, which shrinks offsets toward the window centre and stays near 0.3 px off even on an
identical pair. This stage looks at the full-resolution pixels instead: ``patch0`` is centred on
the match's image0 point, ``patch1`` is sampled (bilinear) on its image1 point, and the network
regresses where the centre of ``patch0`` lies in ``patch1``.

Conventions: a patch is ``PATCH`` x ``PATCH`` pixels, its centre the point (offsets
``k - (PATCH - 1) / 2`` for k = 0 .. PATCH-1; ``PATCH`` is odd, so a patch centred on a whole pixel,
as LoFTR's image0 points are, samples the image's own pixels without interpolating). Input
``(M, 2, PATCH, PATCH)`` float32, each patch normalised to zero mean and unit std
(:func:`normalise_patches`). Output ``(M, 3)``: the correction ``(dx, dy)`` in pixels to add to
the image1 point (x right, y down) and ``log_b``, the log of the Laplace scale of that correction
(pixels): the network's own estimate of how far it may be off.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

#: patch side in pixels: wide enough to hold a match that is off by up to ~4 px and its context,
#: small enough that 1000 matches cost a few tens of milliseconds; odd (see the module docstring)
PATCH = 23
#: channel widths of the four convolution stages (full, 1/2, 1/4, 1/8 of the patch): narrow at
#: full resolution, where most of the multiply-adds are
WIDTHS = (8, 16, 32, 64)
#: width of the hidden fully connected layer
HIDDEN = 64
#: std floor when normalising a patch: a flat patch (deep shadow) stays flat instead of
#: amplifying noise
STD_FLOOR = 1e-3
#: normalised values are clipped here, so one saturated pixel cannot dominate a patch
CLIP = 5.0


def _block(cin: int, cout: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class RefineNet(nn.Module):
    """Early-fusion regressor: both patches as two channels, four 3 x 3 convolution stages (one at
    full patch resolution, three with stride 2), a hidden layer and a linear head to
    ``(dx, dy, log_b)``, run on both orders of the two patches.

    Antisymmetric by construction: with ``g`` the network on (patch0, patch1) and ``g'`` on
    (patch1, patch0), the correction is ``(g - g') / 2`` and ``log_b`` the mean of both. Swapping
    the patches negates the correction, so two identical patches get exactly none and a bias the
    network learned for one order cancels against the other (a plain regressor came out 0.15 px
    off on identical patches after 1000 steps). About 1.2 M multiply-adds per match, both orders
    (:func:`multiply_adds`)."""

    def __init__(self, patch: int = PATCH, widths: tuple[int, ...] = WIDTHS, hidden: int = HIDDEN) -> None:
        super().__init__()
        self.patch = int(patch)
        self.widths = tuple(int(w) for w in widths)
        stages, cin = [], 2
        for k, w in enumerate(self.widths):
            stages.append(_block(cin, w, 1 if k == 0 else 2))
            cin = w
        self.features = nn.Sequential(*stages)
        side = self.patch
        for _ in self.widths[1:]:
            side = (side + 1) // 2
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(cin * side * side, hidden), nn.ReLU(inplace=True),
                                  nn.Linear(hidden, 3))
        # start from "no correction, about a pixel unsure": the first steps then learn the offset
        # instead of undoing a random one
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)

    def forward(self, patches: Tensor) -> Tensor:
        """(M, 2, P, P) normalised patches -> (M, 3): (dx, dy) px and log_b (log px)."""
        m = patches.shape[0]
        both = self.head(self.features(torch.cat([patches, patches.flip(1)], dim=0)))
        forward, backward = both[:m], both[m:]
        return torch.cat([(forward[:, :2] - backward[:, :2]) / 2, (forward[:, 2:] + backward[:, 2:]) / 2], dim=1)


def normalise_patches(patches: Tensor) -> Tensor:
    """Each (P, P) patch of (M, 2, P, P) to zero mean and unit std (std floored at
    :data:`STD_FLOOR`), clipped to +-:data:`CLIP`: brightness and contrast differ between frames
    and carry no position."""
    mean = patches.mean(dim=(2, 3), keepdim=True)
    std = patches.std(dim=(2, 3), keepdim=True).clamp_min(STD_FLOOR)
    return ((patches - mean) / std).clamp(-CLIP, CLIP)


def multiply_adds(model: RefineNet) -> int:
    """Multiply-adds of one match (convolutions and linear layers, both patch orders)."""
    total, side, cin = 0, model.patch, 2
    for k, w in enumerate(model.widths):
        if k:
            side = (side + 1) // 2
        total += side * side * 9 * cin * w
        cin = w
    for layer in model.head:
        if isinstance(layer, nn.Linear):
            total += layer.in_features * layer.out_features
    return 2 * int(total)


def laplace_nll(pred: Tensor, target: Tensor) -> Tensor:
    """Mean negative log-likelihood of ``target`` (M, 2) px under a Laplace distribution per axis
    with location ``pred[:, :2]`` and scale ``exp(pred[:, 2])`` px, up to a constant. A robust
    loss: a patch whose offset cannot be seen (shadow, no texture) is pushed to a large scale
    instead of dragging the mean."""
    log_b = pred[:, 2:3].clamp(-6.0, 4.0)
    return ((pred[:, :2] - target).abs() * torch.exp(-log_b) + log_b).mean()
