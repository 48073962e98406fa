"""``lar tune DATA.h5 --method NAME``: choose a method's hyper-parameters on validation."""

from __future__ import annotations

from typing import Any

import click

from lar_cli.cli.common import quiet_option, slurm_from, slurm_options, tensorboard_option
from lar_cli.core.errors import LarError


@click.command("tune")
@click.argument("data", required=False, type=click.Path(dir_okay=False), metavar="DATA.h5")
@click.option("--method", default=None, help="The method whose hyper-parameters are searched.")
@click.option(
    "--trials",
    type=int,
    default=20,
    show_default=True,
    help="Trials the study should have done (a rerun continues towards this many).",
)
@click.option("--T", "T", type=int, default=None, help="Episode length [default: the file's default_T].")
@click.option("--seed", type=int, default=0, show_default=True, help="Seeds the sampler and every trial's training.")
@click.option(
    "--out",
    type=click.Path(file_okay=False),
    default="tune",
    show_default=True,
    help="A folder, TUNE_DIR: the study goes to TUNE_DIR/<dataset>/<method>/.",
)
@click.option(
    "--space",
    "space_file",
    type=click.Path(dir_okay=False),
    default=None,
    help="JSON file narrowing or replacing the declared search space (docs/tune.md).",
)
@click.option(
    "--sampler",
    type=click.Choice(["random", "tpe"]),
    default="random",
    show_default=True,
    help="random is the paper's protocol.",
)
@click.option("--timeout", "timeout_min", type=float, default=None, help="Start no trial after this many minutes.")
@click.option(
    "--jobs",
    type=int,
    default=1,
    show_default=True,
    help="Workers sharing the study: local processes, or SLURM jobs with --launcher slurm.",
)
@click.option(
    "--storage",
    default=None,
    help="Database URL (postgresql://, mysql://, sqlite:///) shared by workers on many machines"
    " [default: a journal file in the study's folder].",
)
@click.option("--prune", is_flag=True, help="Stop trials below the median of earlier ones at the same epoch.")
@click.option(
    "--summary",
    "summary_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Print the chosen configs under this TUNE_DIR as a Markdown table, then exit.",
)
@slurm_options
@tensorboard_option("each trial's folder (watch them all: tensorboard --logdir TUNE_DIR)")
@quiet_option
def command(
    data: str | None,
    method: str | None,
    summary_dir: str | None,
    slurm_partition: str | None,
    slurm_time: int,
    slurm_cpus: int,
    **given: Any,
) -> None:
    """Search METHOD's hyper-parameters on DATA's validation split; the test split is never read.

    Writes best.json (for lar train --config), trials.csv and trials.png into
    TUNE_DIR/<dataset>/<method>/. Rerunning continues the study.

    \b
    Examples:
      lar tune sun360.h5 --method active-rnn --trials 20
      lar tune sun360.h5 --method seqdp --trials 20 --jobs 2
      lar tune sun360.h5 --method active-rnn --space narrow.json --sampler tpe --prune
      lar tune sun360.h5 --method active-rnn --launcher slurm --jobs 8   # TUNE_DIR on a shared filesystem
      lar tune --summary tune
    """
    from lar_cli.app import tune as tuning  # Optuna is imported only by the command that needs it

    if summary_dir is not None:
        click.echo(tuning.summary_table(summary_dir), nl=False)
        return
    if data is None or method is None:
        raise LarError("lar tune needs DATA.h5 and --method (or --summary TUNE_DIR)")
    # every other option is a field of TuneOptions, of the same name
    options = tuning.TuneOptions(**given, slurm=slurm_from(slurm_partition, slurm_time, slurm_cpus))
    result = tuning.tune(data, method, options)
    if options.quiet:
        return
    if result.stale:
        click.echo(f"requeued {len(result.stale)} trials whose worker had died: {result.stale}", err=True)
    best = "none complete" if result.best is None else f"{result.best:.4f}"
    click.echo(
        f"{result.target.study_name}: {result.done} trials done, best validation accuracy at"
        f" T={result.target.T}: {best}"
    )
    click.echo("wrote " + ", ".join(str(p) for p in result.paths), err=True)
