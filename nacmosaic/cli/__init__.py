"""The ``nacmosaic`` command line: the composition root, the one layer that imports every package.

Each command parses and validates its options, then calls one library function; the commands live
in one module per command group (``synth``, ``train``, ``match``, ``evaluate``, ``build``) and register
here. Importing this package loads neither torch nor ``training``: commands that need them import
lazily.
"""

from __future__ import annotations

import logging

import click
import typer
from typer.core import TyperGroup

from nacbase.errors import NacMosaicError, ParameterError


def flag_for(command: click.Command | None, parameter: str) -> str | None:
    """The option of ``command`` that sets the library parameter ``parameter`` (its longest
    ``--flag``), or None when the command has no such option."""
    if command is None:
        return None
    for param in command.params:
        if param.name == parameter and isinstance(param, click.Option):
            return max(param.opts, key=len)
    return None


class _OneLineErrors(TyperGroup):
    """Turn library errors into a one-line ``Error: ...`` on stderr (exit code 1), no traceback.
    A :class:`ParameterError` is worded with the flag that sets the parameter."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except NacMosaicError as err:
            message = str(err)
            if isinstance(err, ParameterError):
                # set by click before the subcommand runs, so it names the command that failed
                name = ctx.invoked_subcommand
                flag = flag_for(self.get_command(ctx, name) if name else None, err.parameter)
                if flag is not None:
                    message = err.worded_for(flag)
            # typer vendors its own click, so a click.ClickException would not be caught by it:
            # print the one-line message ourselves and exit non-zero.
            typer.echo(f"Error: {message}", err=True)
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
    from nacmosaic.cli import build, evaluate, match, synth, train

    for module in (synth, train, match, evaluate, build):
        module.register(app)


_register_commands()


def main() -> None:
    """Console-script entry point."""
    app(prog_name="nacmosaic")

