"""Shared pytest fixtures."""

import os

# Progress bars off in tests; they are exercised explicitly where needed.
os.environ.setdefault("NACMOSAIC_PROGRESS", "0")
