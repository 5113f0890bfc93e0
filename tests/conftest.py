"""Shared pytest fixtures."""

import os
from pathlib import Path

import pytest

# Progress bars off in tests; they are exercised explicitly where needed.
os.environ.setdefault("NACMOSAIC_PROGRESS", "0")


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> Path:
    """The eval tests' tiny ortho set (:mod:`evalkit`), with its ``fixed-error`` matcher registered."""
    from evalkit import FixedErrorMatcher, write_tiny_dataset
    from nacmosaic.match.base import register_matcher

    root = write_tiny_dataset(tmp_path_factory.mktemp("data") / "unseen")
    register_matcher("fixed-error")(lambda **opts: FixedErrorMatcher(root, **opts))
    return root
