"""What every command shares: the error handling that turns LarError into one line."""

from __future__ import annotations

import click

from lar_cli.errors import LarError


class LarGroup(click.Group):
    """A click group whose commands report :class:`LarError` as ``Error: ...`` and exit 2."""

    def invoke(self, ctx: click.Context):  # noqa: D102 - click's own contract
        try:
            return super().invoke(ctx)
        except LarError as exc:
            raise UserError(str(exc)) from None
        except KeyboardInterrupt:
            raise UserError(
                "interrupted; finished work is kept, rerun the same command to resume", code=130
            ) from None


class UserError(click.ClickException):
    """A one-line error with a chosen exit status (2 for bad input, 130 for Ctrl-C)."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.exit_code = code


quiet_option = click.option(
    "--quiet", is_flag=True, help="No progress bars or chatter (bars are off anyway when not a terminal)."
)
