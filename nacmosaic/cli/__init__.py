"""The ``nacmosaic`` command line: the composition root, the one layer that imports every package.

Each command parses and validates its options, then calls one library function; the commands live
in one module per command group (``synth``, ``train``, ``match``, ``evaluate``, ``build``) and register
here. Importing this package loads neither torch nor ``training``: commands that need them import
lazily.
"""

from __future__ import annotations

import logging
import os
import sys

import typer

from nacmosaic.cli.errors import OneLineErrors


app = typer.Typer(
    cls=OneLineErrors,
    no_args_is_help=True,
    add_completion=False,
    help="Register and mosaic LROC NAC frames across sun angles.",
    pretty_exceptions_enable=False,
)


@app.callback()
def _root(verbose: bool = typer.Option(False, "--verbose", "-v", help="Log debug messages.")) -> None:
    """nacmosaic: synthetic training data, a learned cross-illumination matcher, and mosaics."""
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(message)s",
        handlers=[_log_handler()],
        force=True,
    )
    # GDAL reports every failed open at INFO through rasterio; the one-line error says it better.
    logging.getLogger("rasterio").setLevel(logging.WARNING)
    logging.getLogger("pyogrio").setLevel(logging.WARNING)  # "Created N records" for each footprint layer
    # Dask logs every worker and connection it opens or closes at INFO; its warnings (a lost worker)
    # stay. Its loggers are set from its config when it is imported (later, and in each worker).
    os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "warning")


def _log_handler() -> logging.Handler:
    """Logs go to stderr, so stdout holds only a command's result. On a terminal they are Rich's
    (levels in colour, wrapped to its width); elsewhere (a file, a pipe, a test) one plain
    ``LEVEL message`` line per record, never wrapped, so that grep finds a whole message."""
    stream = sys.stderr
    if stream is not None and stream.isatty():
        from rich.console import Console
        from rich.logging import RichHandler

        return RichHandler(console=Console(stderr=True), show_path=False, show_time=False)
    handler = logging.StreamHandler(stream)
    handler.setFormatter(logging.Formatter("%(levelname)-8s %(message)s"))
    return handler


def _register_commands() -> None:
    from nacmosaic.cli import build, evaluate, inspect, match, refine, synth, train

    for module in (synth, train, refine, match, evaluate, build, inspect):
        module.register(app)


_register_commands()


def main() -> None:
    """Console-script entry point."""
    app(prog_name="nacmosaic")

