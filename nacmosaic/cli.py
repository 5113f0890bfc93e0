"""The ``nacmosaic`` command line. Each command parses and validates its options, then calls one
library function; the commands live in ``cli_*`` modules, one per stage, and register here.

Importing this module loads neither torch nor ``training``: commands that need them import lazily.
"""

from __future__ import annotations

import logging
import sys

import click
import typer
from typer.core import TyperGroup

from nacmosaic.errors import NacMosaicError


class _OneLineErrors(TyperGroup):
    """Turn library errors into a one-line ``Error: ...`` on stderr (exit code 1), no traceback."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except NacMosaicError as err:
            # typer vendors its own click, so a click.ClickException would not be caught by it:
            # print the one-line message ourselves and exit non-zero.
            typer.echo(f"Error: {err}", err=True)
            raise typer.Exit(1) from None


app = typer.Typer(
    cls=_OneLineErrors,
    no_args_is_help=True,
    add_completion=False,
    help="Register and mosaic LROC NAC frames across sun angles.",
    pretty_exceptions_enable=False,
)


@app.callback()
def _root(verbose: bool = typer.Option(False, "--verbose", "-v", help="Log debug messages.")) -> None:
    """nacmosaic: synthetic training data, a learned cross-illumination matcher, and mosaics."""
    from rich.logging import RichHandler

    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(message)s",
        handlers=[RichHandler(console=None, show_path=False, show_time=False)],
        force=True,
    )
    # GDAL reports every failed open at INFO through rasterio; the one-line error says it better.
    logging.getLogger("rasterio").setLevel(logging.WARNING)


def _register_commands() -> None:
    from nacmosaic import cli_build, cli_match, cli_synth, cli_train

    for module in (cli_synth, cli_train, cli_match, cli_build):
        module.register(app)


_register_commands()


def main() -> None:
    """Console-script entry point."""
    app(prog_name="nacmosaic")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
