"""What every command shares: the error handling that turns LarError into one line."""

from __future__ import annotations

import signal

import click

from lar_cli.core.errors import LarError
from lar_cli.core.processes import Terminated


class LarGroup(click.Group):
    """A click group whose commands report :class:`LarError` as ``Error: ...`` and exit 2."""

    def invoke(self, ctx: click.Context):  # noqa: D102 - click's own contract
        try:
            return super().invoke(ctx)
        except LarError as exc:
            raise UserError(str(exc)) from None
        except KeyboardInterrupt as exc:
            raise interrupted(exc) from None


def interrupted(exc: KeyboardInterrupt) -> UserError:
    """Ctrl-C exits 130 and SIGTERM 143 (128 + the signal, as shells report them), one line each."""
    signum = exc.signum if isinstance(exc, Terminated) else signal.SIGINT
    how = "interrupted" if signum == signal.SIGINT else f"terminated ({signal.Signals(signum).name})"
    return UserError(f"{how}; finished work is kept, rerun the same command to resume", code=128 + signum)


class UserError(click.ClickException):
    """A one-line error with a chosen exit status (2 for bad input, 130 for Ctrl-C, 143 for SIGTERM)."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.exit_code = code


quiet_option = click.option(
    "--quiet", is_flag=True, help="No progress bars or chatter (bars are off anyway when not a terminal)."
)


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
