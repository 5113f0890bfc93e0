"""Error types shared by every layer. Every user-facing failure is a :class:`NacMosaicError` whose
message names the file (or parameter) and the problem in one line; the CLI prints it without a
traceback.

Subclasses also inherit the builtin they resemble, so callers may catch ``ValueError`` or
``OSError`` as usual.
"""

from __future__ import annotations


def first_line(err: BaseException, limit: int | None = None) -> str:
    """The first line of ``err``'s message (at most ``limit`` characters), or its type name when
    it has none: how a library's multi-line error is quoted inside a one-line message."""
    text = str(err).strip()
    line = text.splitlines()[0] if text else type(err).__name__
    return line if limit is None else line[:limit]


class NacMosaicError(Exception):
    """Root of all nacmosaic errors. ``str(err)`` is a complete one-line message."""


class InputError(NacMosaicError, ValueError):
    """A parameter or option value is invalid (e.g. sun elevation outside 0-90 deg)."""


class ParameterError(InputError):
    """A library parameter has an invalid value. ``parameter`` is the Python name (``grid_shifts``);
    the CLI shows the flag that sets it (``--grid-shifts``) in its place."""

    def __init__(self, parameter: str, problem: str):
        self.parameter = parameter
        self.problem = problem
        super().__init__(f"{parameter} {problem}")

    def worded_for(self, name: str) -> str:
        """The message with ``name`` (e.g. a CLI flag) standing for the parameter."""
        return f"{name} {self.problem}"


class RasterReadError(NacMosaicError, OSError):
    """A file could not be read as a raster, or its contents are unusable."""


class UnsupportedFormatError(RasterReadError):
    """A file exists but is not in a format nacmosaic reads."""


class OutputError(NacMosaicError, OSError):
    """An output cannot be written (exists without --overwrite, equals an input, holds other data)."""


class DatasetError(NacMosaicError, ValueError):
    """A dataset directory or manifest is missing, corrupt or inconsistent."""


class ModelError(NacMosaicError, ValueError):
    """A model file or checkpoint is missing, corrupt, fails its checksum or mismatches its config."""


class RegistrationError(NacMosaicError, RuntimeError):
    """Frames could not be registered (no overlap, too few inliers, disconnected graph)."""
