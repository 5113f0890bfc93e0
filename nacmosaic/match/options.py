"""The settings of LoFTR matching, one frozen object shared by ``match``, build's dense retry, the
eval suffixes (``+dense``, ``+2way``, ``+sharp``) and every LoFTR back end.

Light on purpose: it imports no onnxruntime, torch or training, so the command line reads its
defaults for its help texts without loading a model runtime.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

from nacbase.errors import ParameterError

#: longest working side (px) an image is resized to before matching
DEFAULT_MAX_SIZE = 1024
#: the ``max_fine_std`` of ``+sharp`` / ``--max-fine-std`` on the plain 8 px grid (half-window
#: units), chosen in eval (docs/eval/) for the most registered pairs beyond 90 deg
DEFAULT_MAX_FINE_STD = 0.9
#: the ``max_fine_std`` of ``+sharp`` on the dense grid: with four times the matches the count no
#: longer binds, so a stricter limit pays (docs/eval/)
DENSE_MAX_FINE_STD = 0.7
#: the coarse-grid shifts of the dense variant (eval's ``+dense``, build's retry): a 4 px grid
DENSE_GRID_SHIFTS = 4
#: the refinement stage's acceptance (:mod:`nacmosaic.match.refine`): the largest Laplace scale
#: (px) the network may give a correction that is taken. Registration decides it, since a bias
#: does not average out over a pair's matches: on the bundled samples 0.5 placed every frame
#: closer to the truth than the stage off (0.05-0.22 px against 0.15-0.30), while 1.5, which
#: RA-1 alone would choose (``bench/bench_refine.py``), put two frames 0.46-0.53 px off
DEFAULT_REFINE_MAX_SCALE_PX = 0.5
#: a refinement correction longer than this (px) means the two patches show different ground: the
#: fine stage's error is far smaller than a patch
DEFAULT_REFINE_MAX_CORRECTION_PX = 4.0
#: refinement passes over the matches: a second pass, from the corrected point, took the identical
#: pair's median error from 0.039 to 0.008 px and RA-1 at 180 deg from 68 to 75 % for 0.04 s
#: per 1000 matches
DEFAULT_REFINE_ITERATIONS = 2
#: the grid-shift counts the pipeline implements: the unshifted grid, plus the diagonal half-cell
#: shift, plus the right and down ones
GRID_SHIFT_CHOICES = (1, 2, 4)


def sharp_fine_std(grid_shifts: int) -> float:
    """The fine-std limit ``+sharp`` applies on a grid of ``grid_shifts`` shifts: the dense grid
    affords a stricter one."""
    return DENSE_MAX_FINE_STD if grid_shifts == DENSE_GRID_SHIFTS else DEFAULT_MAX_FINE_STD


@dataclass(frozen=True)
class LoftrOptions:
    """How a LoFTR matcher matches (the model is chosen separately).

    ``max_size``: longest working side in pixels (images are resized down, never up, to sides that
    are multiples of the coarse stride). ``threshold``: coarse dual-softmax confidence a match must
    exceed, in [0, 1); None = the model's. ``border_rm``: coarse cells dropped at each image edge;
    None = the model's. ``two_way_fine``: refine each match both ways and take the
    inverse-variance mean. ``max_fine_std``: drop the matches whose fine heat map has a larger std
    (half-window units, the larger of both ways'); None keeps them all. ``grid_shifts``: match on
    the coarse grid at 1, 2 or 4 half-cell shifts and pool the matches. ``refine``: move each
    match by the model's full-resolution refinement stage where the model has one
    (:mod:`nacmosaic.match.refine`; a model without it ignores the setting). ``max_matches``:
    refine at most this many coarse matches per call, the most confident in each block of cells
    spread over image0 (:func:`~nacmosaic.match.coarse_selection.spread_by_confidence`; shared
    between the shifted grids); None refines them all. The fine and refinement stages cost about
    half a call per 1400 matches, so a caller that keeps only a few dozen per image saves that.
    """

    max_size: int = DEFAULT_MAX_SIZE
    threshold: float | None = None
    border_rm: int | None = None
    two_way_fine: bool = False
    max_fine_std: float | None = None
    grid_shifts: int = 1
    refine: bool = True
    max_matches: int | None = None

    def __post_init__(self) -> None:
        # plain Python values, whatever numeric types the caller passed (numpy ints, CLI floats)
        for name, kind in (("max_size", int), ("threshold", float), ("border_rm", int), ("two_way_fine", bool),
                           ("max_fine_std", float), ("grid_shifts", int), ("refine", bool),
                           ("max_matches", int)):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, kind(value))
        if self.max_size < 1:
            raise ParameterError("max_size", f"must be a positive number of pixels (got {self.max_size})")
        if self.threshold is not None and not 0.0 <= self.threshold < 1.0:
            raise ParameterError("threshold", f"must lie in [0, 1) (got {self.threshold})")
        if self.border_rm is not None and self.border_rm < 0:
            raise ParameterError("border_rm", f"must be a non-negative number of cells (got {self.border_rm})")
        if self.max_fine_std is not None and not self.max_fine_std > 0:
            raise ParameterError("max_fine_std", f"must be positive, in half-window units (got {self.max_fine_std})")
        if self.max_matches is not None and self.max_matches < 1:
            raise ParameterError("max_matches", f"must be at least 1 (got {self.max_matches})")
        if self.grid_shifts not in GRID_SHIFT_CHOICES:
            raise ParameterError("grid_shifts", f"must be 1, 2 or 4 (got {self.grid_shifts})")

    @classmethod
    def from_kwargs(cls, **options) -> "LoftrOptions":
        """Options from keyword arguments named after the fields; any other name raises
        :class:`ParameterError` naming it."""
        known = {f.name for f in fields(cls)}
        for name in options:
            if name not in known:
                raise ParameterError(name, f"is not a LoFTR option (choose from {', '.join(sorted(known))})")
        return cls(**options)

    def with_dense_grid(self) -> "LoftrOptions":
        """These options on the dense grid (:data:`DENSE_GRID_SHIFTS` half-cell shifts; eval's ``+dense``)."""
        return replace(self, grid_shifts=DENSE_GRID_SHIFTS)

    def with_two_way_fine(self) -> "LoftrOptions":
        """These options with two-way fine refinement (eval's ``+2way``)."""
        return replace(self, two_way_fine=True)

    def with_sharp_fine(self) -> "LoftrOptions":
        """These options dropping flat fine heat maps at this grid's limit (:func:`sharp_fine_std`;
        eval's ``+sharp``)."""
        return replace(self, max_fine_std=sharp_fine_std(self.grid_shifts))

    def dense_variant(self) -> "LoftrOptions":
        """The dense variant's recipe (build's retry of a pair short of inliers, eval's
        ``+dense+2way+sharp``): the dense grid, two-way refinement, the dense grid's std limit."""
        return self.with_dense_grid().with_two_way_fine().with_sharp_fine()
