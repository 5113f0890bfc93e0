"""CLI commands for the build stage (registered by :mod:`nacmosaic.cli`)."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Add this stage's commands to the root app."""
