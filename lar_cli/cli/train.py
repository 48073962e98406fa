"""``lar train DATA.h5 --method NAME``: train one method into a run directory."""

from __future__ import annotations

import json

import click

from lar_cli.cli.common import device_option, quiet_option, tensorboard_option
from lar_cli.core.errors import LarError
from lar_cli.data.viewgrid import open_viewgrid


def print_options(data: str, method: str) -> None:
    """Print METHOD's options with their defaults for DATA's dataset kind (which picks some)."""
    from lar_cli.methods import get_method
    from lar_cli.training.configs import dataset_kind, options_text

    impl = get_method(method)
    kind = dataset_kind(open_viewgrid(data).meta)
    if not impl.config_class.keys():
        click.echo(f"{method} has no options")
        return
    click.echo(f"{method} options (--set key=value) and their defaults for a {kind} file:")
    click.echo(options_text(impl.config_class.for_kind(kind)))


def with_shortcuts(overrides: tuple[str, ...], epochs: int | None, policy_from: str | None) -> tuple[str, ...]:
    """``--epochs N`` and ``--policy-from RUN`` as the ``--set`` they stand for (giving both is ambiguous)."""
    given = {item.partition("=")[0].strip() for item in overrides}
    for option, key, value in (("--epochs N", "max_epochs", epochs), ("--policy-from RUN", "policy_from", policy_from)):
        if value is None:
            continue
        if key in given:
            raise LarError(f"{option} is --set {key}={option.split()[1]}: give one of them")
        overrides = (*overrides, f"{key}={value}")
    return overrides


class TrainCommand(click.Command):
    """``lar train``, whose help ends with the registered methods: the registry (and torch) is
    imported for ``lar train --help`` only, so ``lar --help`` stays fast."""

    def format_epilog(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        from lar_cli.methods import get_method, method_names

        with formatter.section("Methods (--method NAME: its row of Table 1)"):
            formatter.write_dl([(name, get_method(name).label) for name in method_names()])


@click.command("train", cls=TrainCommand)
@click.argument("data", type=click.Path(dir_okay=False), metavar="DATA.h5")
@click.option("--method", required=True, help="The method (a row of Table 1) to train; listed below.")
@click.option("--seed", type=int, default=0, show_default=True, help="Fixes every random choice.")
@click.option("--T", "T", type=int, default=None, help="Episode length [default: the file's default_T].")
@click.option(
    "--out",
    type=click.Path(file_okay=False),
    default=None,
    metavar="DIR",
    help="A folder: the run directory [default: runs/<data stem>/<method>-T<T>-seed<seed>].",
)
@click.option(
    "--config",
    "config_file",
    type=click.Path(dir_okay=False),
    default=None,
    help="JSON file of hyper-parameters (a run's config.json works too).",
)
@click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="KEY=VALUE",
    help="Override one hyper-parameter (repeatable); --list-options shows the keys.",
)
@click.option(
    "--epochs",
    type=click.IntRange(1),
    default=None,
    help="At most N epochs (the same as --set max_epochs=N); a quick look: --epochs 3 --set min_epoch_episodes=256.",
)
@click.option(
    "--policy-from",
    type=click.Path(file_okay=False),
    default=None,
    metavar="RUN",
    help="transferred-look-around, fine-tuned-look-around: the look-around run whose policy is transferred"
    " (the same as --set policy_from=RUN).",
)
@click.option("--list-options", is_flag=True, help="Print the method's options and defaults for DATA, then exit.")
@click.option("--resume", is_flag=True, help="Continue an interrupted run from its last checkpoint.")
@click.option("--overwrite", is_flag=True, help="Delete an existing run in --out and start again.")
@click.option("--wait", is_flag=True, help="If another process is training --out, wait for it instead of stopping.")
@tensorboard_option("DIR/tensorboard (watch: tensorboard --logdir DIR)")
@device_option("training")
@quiet_option
def command(
    data: str,
    method: str,
    seed: int,
    T: int | None,
    out: str | None,
    config_file: str | None,
    overrides: tuple[str, ...],
    epochs: int | None,
    policy_from: str | None,
    list_options: bool,
    resume: bool,
    overwrite: bool,
    wait: bool,
    tensorboard: bool,
    device: str,
    quiet: bool,
) -> None:
    """Train METHOD on the view grid DATA; early stopping on validation accuracy at step T.

    \b
    Examples:
      lar train sun360.h5 --method lookahead-active-rnn --seed 0 --out runs/la0
      lar train sun360.h5 --method active-rnn --list-options     # the keys --set takes
      lar train sun360.h5 --method active-rnn --set lr=0.01 --set baseline=majority
      lar train sun360.h5 --method active-rnn --out runs/a0 --resume   # after an interruption
      lar train sun360.h5 --method active-rnn --epochs 3 --set min_epoch_episodes=256   # a quick look
      lar train sun360.h5 --method active-rnn --out runs/a0 --tensorboard   # watch: tensorboard --logdir runs/a0
      lar train sun360.h5 --method look-around --out runs/look0                  # complete the grid
      lar train sun360.h5 --method transferred-look-around --policy-from runs/look0 --out runs/tr0
    """
    if list_options:
        print_options(data, method)
        return
    from lar_cli.app import train_run  # torch: only when run

    run = train_run(
        data,
        method,
        out=out,
        seed=seed,
        T=T,
        config_file=config_file,
        overrides=with_shortcuts(overrides, epochs, policy_from),
        resume=resume,
        overwrite=overwrite,
        device=device,
        quiet=quiet,
        wait=wait,
        tensorboard=tensorboard,
    )
    if quiet:
        return
    click.echo(f"run: {run.path}")
    best = json.loads(run.finished_path.read_text(encoding="utf-8"))
    if "best_val_acc" in best:
        accs = " ".join(f"{a:.3f}" for a in best["best_val_acc"])
        click.echo(f"best epoch {best['best_epoch']} of {best['epochs']}: val accuracy per step {accs}")
    if "best_val_error" in best:
        errors = " ".join(f"{e:.1f}" for e in best["best_val_error"])
        click.echo(f"best epoch {best['best_epoch']} of {best['epochs']}: val completion error x1000 per step {errors}")
