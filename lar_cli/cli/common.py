"""What every command shares: the error handling that turns every error a user can meet into
one line (ours, click's usage errors, a file that cannot be written, an interruption), and the
command line as it was typed, for a file to name the command that wrote it."""

from __future__ import annotations

import shlex
import signal
import sys
from collections.abc import Sequence
from typing import Any

import click
from click.exceptions import NoArgsIsHelpError

from lar_cli.core.errors import LarError
from lar_cli.core.processes import Terminated

# What an interrupted command leaves, and how to go on from there (true for each command).
KEPT_ON_INTERRUPT = "finished work is kept, rerun the same command to resume"
ON_INTERRUPT = {
    "lar train": "the run keeps its finished epochs; rerun it with --resume to continue",
    "lar tune": "finished trials are kept; rerun the same command to continue the study",
    "lar eval": "finished runs' results are cached; rerun the same command to go on",
    "lar prepare sun360": KEPT_ON_INTERRUPT,
    "lar reproduce": KEPT_ON_INTERRUPT,
}
NOTHING_KEPT = "nothing half-written is left; rerun the same command to start again"
TYPED = "lar.typed"  # where the top group keeps the words of the command line (Context.meta)


class LarGroup(click.Group):
    """A click group whose commands report :class:`LarError`, an unwritable file and an
    interruption in one line each, and (as the top group) click's usage errors too."""

    def make_context(
        self, info_name: str | None, args: Sequence[str], parent: click.Context | None = None, **extra: Any
    ) -> click.Context:
        """Click's, keeping the words after the program's name as typed (:func:`command_line`);
        parsing consumes them."""
        typed = list(args)
        ctx = super().make_context(info_name, args, parent, **extra)
        ctx.meta.setdefault(TYPED, typed)  # the top group's: meta is shared by every context below
        return ctx

    def invoke(self, ctx: click.Context):  # noqa: D102 - click's own contract
        try:
            return super().invoke(ctx)
        except LarError as exc:
            raise UserError(str(exc)) from None
        except KeyboardInterrupt as exc:
            raise interrupted(exc, command_name(ctx)) from None
        except OSError as exc:
            if exc.filename is None:
                raise
            raise UserError(f"{exc.filename}: {exc.strerror or exc}") from None

    def main(self, *args: Any, standalone_mode: bool = True, **kwargs: Any) -> Any:
        """Click's own errors as one line too: ``Error: <what> (see 'lar eval -h')``, exit 2,
        instead of the usage line, a "Try" line, a blank line and the error."""
        if not standalone_mode:
            return super().main(*args, standalone_mode=False, **kwargs)
        try:
            code = super().main(*args, standalone_mode=False, **kwargs)
        except NoArgsIsHelpError as exc:  # a bare ``lar`` or ``lar prepare``: the help, as usual
            exc.show()
            sys.exit(exc.exit_code)
        except click.UsageError as exc:
            where = f" (see '{exc.ctx.command_path} -h')" if exc.ctx is not None else ""
            click.echo(f"Error: {exc.format_message()}{where}", err=True)
            sys.exit(exc.exit_code)
        except click.ClickException as exc:
            exc.show()
            sys.exit(exc.exit_code)
        except click.Abort:
            click.echo("Aborted!", err=True)
            sys.exit(1)
        sys.exit(code if isinstance(code, int) else 0)


def command_name(ctx: click.Context) -> str:
    """The command ``ctx`` is running, by the names of its groups (``lar prepare sun360``),
    however the program was started (``lar`` or ``python -m lar_cli``)."""
    names = [ctx.invoked_subcommand or ""]
    while ctx is not None:
        names.insert(0, ctx.command.name or "")
        ctx = ctx.parent
    return " ".join(names).strip()


def command_line(ctx: click.Context) -> str:
    """The command line ``ctx`` runs, as typed (paths as given, options in their order), after
    the program's name: ``lar eval runs/ --split val``, however the program was started."""
    return shlex.join([ctx.find_root().command.name or "lar", *ctx.meta[TYPED]])


def interrupted(exc: KeyboardInterrupt, command: str) -> UserError:
    """Ctrl-C exits 130 and SIGTERM 143 (128 + the signal, as shells report them), one line
    each, saying what ``command`` (``lar train``) keeps and how to go on."""
    signum = exc.signum if isinstance(exc, Terminated) else signal.SIGINT
    how = "interrupted" if signum == signal.SIGINT else f"terminated ({signal.Signals(signum).name})"
    return UserError(f"{how}; {ON_INTERRUPT.get(command, NOTHING_KEPT)}", code=128 + signum)


class UserError(click.ClickException):
    """A one-line error with a chosen exit status (2 for bad input, 130 for Ctrl-C, 143 for SIGTERM)."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.exit_code = code


def device_option(what: str):
    """``--device``, parsed and checked once, before the command does anything
    (:func:`lar_cli.core.devices.resolve_device`); ``what`` says what runs there."""

    def parse(_ctx: click.Context, _param: click.Parameter, value: str) -> str:
        from lar_cli.core.devices import resolve_device

        return resolve_device(value)

    return click.option(
        "--device",
        default="cpu",
        show_default=True,
        callback=parse,
        help=f"Device for {what}: cpu, cuda, cuda:N or auto (cuda where there is one).",
    )


def tensorboard_option(where: str):
    """``--tensorboard``: each epoch's metrics as TensorBoard events too, in ``where``; checked
    for the optional package before the command starts (lar_cli.core.tensorboard)."""
    return click.option(
        "--tensorboard",
        is_flag=True,
        help=f"Also write every epoch's metrics as TensorBoard events into {where};"
        " needs pip install 'lar[tensorboard]'.",
    )


overwrite_option = click.option(
    "--overwrite",
    is_flag=True,
    help="Replace an OUT made with other settings or inputs (default: refuse it; "
    "one made with the same settings is reported done and left alone).",
)


def _set_verbose(_ctx: click.Context, _param: click.Parameter, verbose: bool) -> None:
    from lar_cli.core.progress import set_verbose

    set_verbose(verbose)


def quiet_option(command):
    """``--quiet`` (no bars, no chatter: errors only) and ``-v/--verbose`` (progress lines in a
    terminal too, beside the bars); see lar_cli.core.progress."""
    command = click.option(
        "-v",
        "--verbose",
        is_flag=True,
        expose_value=False,
        callback=_set_verbose,
        help="Also print progress lines in a terminal (a log or pipe always gets them).",
    )(command)
    return click.option(
        "--quiet", is_flag=True, help="No progress bars or messages, errors only (bars are off when not a terminal)."
    )(command)


def slurm_options(command):
    """``--launcher`` and the ``--slurm-*`` options, for a command whose work can run as SLURM jobs
    (read back with :func:`slurm_from`)."""
    options = [
        click.option("--launcher", type=click.Choice(["local", "slurm"]), default="local", show_default=True),
        click.option("--slurm-partition", default=None, help="SLURM partition for --launcher slurm."),
        click.option("--slurm-time", default=240, show_default=True, help="Minutes each SLURM job may run."),
        click.option("--slurm-cpus", default=2, show_default=True, help="CPUs per SLURM job (= its torch threads)."),
    ]
    for option in reversed(options):
        command = option(command)
    return command


def slurm_from(partition: str | None, time_min: int, cpus: int):
    """The :class:`~lar_cli.app.slurm.SlurmOptions` of the options :func:`slurm_options` added."""
    from lar_cli.app.slurm import SlurmOptions

    return SlurmOptions(partition=partition, time_min=time_min, cpus=cpus)


def parse_size(text: str, option: str) -> tuple[int, int]:
    """Parse ``AxB`` (e.g. ``12x12`` or ``512x256``) into two positive ints, or fail in one line."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() and int(p) > 0 for p in parts):
        raise click.BadParameter(f"'{text}' is not of the form AxB with positive integers", param_hint=option)
    return int(parts[0]), int(parts[1])
