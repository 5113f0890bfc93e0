"""How the command line reports library errors: one line, naming the flag rather than the
library parameter."""

from __future__ import annotations

import click
import typer
from typer.core import TyperGroup

from nacbase.errors import NacMosaicError, ParameterError

#: the packages of the ``train`` extra (pyproject.toml): a command that fails to import one of them
#: needs that extra, which a plain install leaves out
TRAINING_PACKAGES = ("torch", "kornia", "onnx", "matplotlib")
#: how to get them, in the words the README uses
TRAINING_EXTRA_HINT = "pip install -e '.[train]'"


def missing_training_package(err: ImportError) -> str | None:
    """The top-level name of the training package whose absence raised ``err``, else None."""
    root = (err.name or "").split(".")[0]
    return root if root in TRAINING_PACKAGES else None


def flag_for(command: click.Command | None, parameter: str) -> str | None:
    """The option of ``command`` that sets the library parameter ``parameter`` (its longest
    ``--flag``), or None when the command has no such option."""
    if command is None:
        return None
    for param in command.params:
        # typer's options subclass its own vendored click, so test the kind, not the class
        if param.name == parameter and getattr(param, "param_type_name", None) == "option":
            return max(param.opts, key=len)
    return None


class OneLineErrors(TyperGroup):
    """A command group that turns library errors into a one-line ``Error: ...`` on stderr (exit
    code 1), no traceback. A :class:`ParameterError` is worded with the flag that sets the
    parameter. Nested groups (``synth``) use this class too, so the flag is looked up among the
    options of the command that actually ran."""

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
        except ImportError as err:
            package = missing_training_package(err)
            if package is None:
                raise
            typer.echo(f"Error: this command needs the training extra: {TRAINING_EXTRA_HINT} "
                       f"({package} is not installed)", err=True)
            raise typer.Exit(1) from None
