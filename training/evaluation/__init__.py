"""``nacmosaic eval``: matchers side by side on synth pair datasets, per sun-geometry cell.

Modules, in the order a run uses them: :mod:`~training.evaluation.config` (settings, report
names), :mod:`~training.evaluation.specs` (matcher specs such as ``loftr+2way+sharp``),
:mod:`~training.evaluation.torch_matcher` (``ckpt:PATH``), :mod:`~training.evaluation.metrics`
(per-pair scores), :mod:`~training.evaluation.results` (the per-pair records),
:mod:`~training.evaluation.journal` (``results.jsonl``), :mod:`~training.evaluation.aggregate`
(cells, headline, sweep), :mod:`~training.evaluation.tables` and :mod:`~training.evaluation.plots`
(the report's files), and :mod:`~training.evaluation.run` (:func:`~training.evaluation.run.evaluate`,
which runs them all).

For every pair of every set, each matcher matches ``image0`` against ``image1`` (no masks: the
matchers never see the shadow masks). A match's reprojection error is the distance in pixels
between its image1 point and the ground-truth image of its image0 point
(``PairSample.map_points``); a match whose image0 point has no ground truth (it leaves image1, or is
occluded / off terrain in a perspective pair) counts as wrong. Pairs are grouped into cells of
(azimuth difference, elevation difference), binned to ``az_bin_deg`` / ``el_bin_deg`` (bin centres
are multiples of the bin width). Per cell and matcher (:func:`~training.evaluation.aggregate.aggregate`):

- ``ra1``, ``ra5``: percent of all the cell's matches with error under the two
  ``EvalConfig.thresholds_px`` (1 px / 5 px by default; pooled over pairs); 0 when there are no
  matches (the ``matches`` column tells the two cases apart);
- ``matches_per_pair``: mean match count; ``seconds_per_pair``: mean wall time of ``match()``;
- ``lit_cells_per_pair``: mean count of cells of image0 on LoFTR's coarse grid whose centre is
  sunlit and whose ground-truth image is inside image1 and sunlit there (raw shadow masks;
  :func:`~training.evaluation.metrics.lit_shared_cells`): how much lit ground the pair shares.
  Where it is small the pair is nearly all shadow in one image (a sun on the horizon): a matcher
  can only be right there by context, never by texture.
- ``reg1``, ``reg5``: percent of the cell's pairs *registered* within the same two thresholds:
  image1 is placed from the pair's matches as ``nacmosaic build`` places a frame (its pair fit,
  acceptance rule and regularised adjustment with image0 fixed) and compared with the ground
  truth on a grid of image0 points (:func:`~training.evaluation.metrics.registration_error`); a
  pair build would reject counts as not registered. RA-k says how many matches are right; this
  says whether they are enough to place the frame, which is what a mosaic needs. Ortho sets only
  (NaN for perspective pairs): a map-projected frame pair differs by a plane transform, a
  perspective pair over relief does not, and which plane a fit picks there says nothing about the
  matcher.

The report folder holds ``cells.csv`` (one row per set, matcher and cell), ``pairs.csv`` (one row
per pair and matcher), ``summary.json`` (headline numbers and notes on skipped matchers),
``summary.md`` (a table for the README), ``heatmap_<set>.png`` (one panel per metric, one matcher
per row, cells annotated; azimuth difference across, elevation difference down) and
``lit_<set>.png`` (correct matches against shared lit ground for the hard pairs, azimuth
difference from :data:`~training.evaluation.aggregate.HARD_AZ_DEG`).

``results.jsonl`` is the report's raw data, one JSON line per pair and matcher (the ``pairs.csv``
row plus its operating-point counts), appended as each pair finishes. ``--resume`` reuses the lines
of an interrupted (or finished) report instead of matching those pairs again: a line is reused only
for the same dataset folder, matcher, weights (:func:`~training.evaluation.specs.matcher_fingerprint`)
and per-pair settings (``max_size``, error thresholds, sweep floors, build's placement); anything
else is matched again. So a long run killed half-way continues where it stopped, and a matcher can
be added to a finished report without re-running the others. A change to a matcher's code (not its
weights) calls for ``--overwrite``.

Operating points: a matcher's own threshold is one choice of how many matches to return. The
report also keeps, per pair, only the matches whose confidence exceeds each floor of
``EvalConfig.sweep`` (LoFTR: the coarse dual-softmax score; SIFT: one minus its ratio-test
ratio over the ratio threshold) and gives the headline numbers at every floor
(:func:`~training.evaluation.aggregate.sweep_table`): ``sweep.csv``, a second table in
``summary.md`` and ``sweep_<set>.png`` (mean RA-1 / RA-5 of the hard cells against mean matches per
pair, with the cells on target). A floor below a matcher's own threshold changes nothing for it.
"""
