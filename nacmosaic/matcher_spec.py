"""A matcher as a picklable recipe, so every Dask worker process builds its own and keeps it.

A learned matcher holds ONNX Runtime sessions, which cannot be pickled and take a while to load,
so a task carries a :class:`MatcherSpec` (the matcher's name and the sha256 of its model graphs)
and calls :meth:`MatcherSpec.matcher`, which builds the matcher once per process and reuses it
for every later task there. The bundled model is read by each worker from its own installed
nacmosaic package; an ``onnx:PATH`` model is read from PATH (made absolute here), which every
worker must see, as it sees the frames. A worker whose model graphs differ from the client's
refuses to match (:class:`ModelError`) instead of writing a different mosaic. In the client the
spec hands back the matcher the build already made, so a serial build loads it once, as before.
"""

from __future__ import annotations

import json

import threading
from dataclasses import dataclass
from pathlib import Path

from nacbase.errors import ModelError

#: prefix of a matcher name that points at an exported model file (see nacmosaic.match.base)
ONNX_PREFIX = "onnx:"

# the matchers this process has built, by spec; the lock keeps two threads of one worker from
# loading the same model twice
_MATCHERS: dict["MatcherSpec", object] = {}
_LOCK = threading.Lock()


@dataclass(frozen=True)
class MatcherSpec:
    """``name``: what :func:`nacmosaic.match.base.get_matcher` takes (``sift``, ``loftr``,
    ``onnx:/ABSOLUTE/PATH``); ``model_sha256``: the sha256 of the graphs of the model the client
    loaded (:func:`model_digest`), None for a matcher without a model file."""

    name: str
    model_sha256: tuple[str | None, ...] | None = None

    @classmethod
    def of(cls, name: str, matcher) -> "MatcherSpec":
        """The spec of ``matcher``, built in this process from ``name``; this process's tasks
        use that matcher from now on."""
        if name.startswith(ONNX_PREFIX):
            name = ONNX_PREFIX + str(Path(name[len(ONNX_PREFIX):]).absolute())
        spec = cls(name, model_digest(matcher))
        with _LOCK:
            _MATCHERS[spec] = matcher
        return spec

    def matcher(self):
        """This process's matcher for the spec, built on first use (ModelError when its model
        graphs differ from the client's)."""
        with _LOCK:
            found = _MATCHERS.get(self)
            if found is None:
                from nacmosaic.match.base import get_matcher

                found = get_matcher(self.name)
                if model_digest(found) != self.model_sha256:
                    raise ModelError(f"{self.name}: this worker's model graphs (sha256 "
                                     f"{_short(model_digest(found))}) differ from the client's "
                                     f"({_short(self.model_sha256)}); install the same nacmosaic on every worker")
                _MATCHERS[self] = found
        return found


def model_digest(matcher) -> tuple[str | None, ...] | None:
    """The sha256 of ``matcher``'s coarse and fine graphs as its manifest records them (the
    graphs are verified against them when loaded), then, for a model with a refinement stage,
    that graph's sha256 and its acceptance settings (they change the matches too); None for a
    matcher without a model."""
    manifest = getattr(matcher, "manifest", None)
    if manifest is None:
        return None
    if manifest.refine is None:
        return manifest.coarse_sha256, manifest.fine_sha256
    settings = {k: manifest.refine_settings.get(k) for k in ("patch", "max_scale_px", "max_correction_px", "iterations")}
    return manifest.coarse_sha256, manifest.fine_sha256, manifest.refine_sha256, json.dumps(settings, sort_keys=True)


def _short(digest) -> str:
    return "none" if digest is None else "/".join((d or "?")[:12] for d in digest)
