"""``lar reproduce [DATA.h5 ...]``: every method over the seeds, evaluated, tabulated and plotted."""

from __future__ import annotations

from typing import Any

import click

from lar_cli.cli.common import quiet_option, slurm_from, slurm_options, tensorboard_option
from lar_cli.cli.eval import parse_steps
from lar_cli.data.synthetic import LATEST, VERSIONS


@click.command("reproduce")
@click.argument("data", nargs=-1, type=click.Path(dir_okay=False))
@click.option("--seeds", default=5, show_default=True, help="Training seeds per method (0..N-1).")
@click.option(
    "--methods",
    default="all",
    show_default=True,
    help="'all' (Table 1) or a comma-separated list of methods and groups: transfer (the look-around"
    " policies transferred to recognition), lookaround (the completion rows); a readout trains the"
    " method it reads, a transfer the look-around run it needs.",
)
@click.option(
    "--out",
    default="lar-out",
    show_default=True,
    type=click.Path(file_okay=False),
    metavar="DIR",
    help="A folder: runs go to DIR/runs, the tables, plot and results.json to DIR.",
)
@click.option(
    "--benchmark-version",
    type=click.Choice([str(v) for v in VERSIONS]),
    default=str(LATEST),
    show_default=True,
    help="Without DATA: the built-in benchmark's version (1 reruns tables made before version 2).",
)
@click.option(
    "--jobs",
    default=1,
    show_default=True,
    help="Runs trained at once (local launcher), and runs evaluated at once.",
)
@slurm_options
@click.option("--steps", default="2,3,5", show_default=True, help="Table columns: accuracy after these steps.")
@click.option("--starts", default="all", show_default=True, help="Evaluation start poses: all, spread or K.")
@click.option(
    "--tuned",
    type=click.Path(file_okay=False),
    default=None,
    help="A lar tune TUNE_DIR: train every method with its config chosen on validation.",
)
@click.option(
    "--tune",
    "tune_trials",
    type=int,
    default=None,
    metavar="N",
    help="First tune every method with hyper-parameters (N trials each, on validation), then train with"
    " the chosen configs; a rerun continues the studies.",
)
@click.option(
    "--tune-dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Where --tune puts its studies [default: OUT/tune].",
)
@click.option(
    "--per-T",
    "per_T",
    is_flag=True,
    help="Train a run for every column's T (methods whose training depends on T) instead of reading"
    " the shorter columns off the run trained for the dataset's T.",
)
@click.option("--wait", is_flag=True, help="If another lar reproduce is writing OUT, wait for it instead of stopping.")
@tensorboard_option("each run's folder (watch them all: tensorboard --logdir OUT/runs)")
@quiet_option
def command(
    data: tuple[str, ...],
    out: str,
    benchmark_version: str,
    slurm_partition: str | None,
    slurm_time: int,
    slurm_cpus: int,
    steps: str,
    starts: str,
    **given: Any,
) -> None:
    """Reproduce Table 1 on the view-grid files DATA (the built-in benchmark without DATA).

    Finished runs are skipped, so an interrupted reproduction resumes when rerun.

    \b
    Examples:
      lar reproduce --jobs 2                           # the built-in benchmark, into lar-out/
      lar reproduce --jobs 2 --benchmark-version 1     # its first version, as earlier tables
      lar reproduce sun360.h5 germs.h5 --out table1     # your prepared files
      lar reproduce sun360.h5 --launcher slurm --slurm-partition gpu
      lar reproduce sun360.h5 --tuned tune             # configs chosen by lar tune
      lar reproduce --methods all,transfer,lookaround    # Table 1, the transferred look-around policies, the completion table
      lar reproduce sun360.h5 --tune 20 --jobs 2       # tune every method first, then train
      lar reproduce sun360.h5 --per-T                  # a run for each column's T
    """
    from lar_cli.app.reproduce import ReproduceOptions, reproduce  # torch: only when run
    from lar_cli.evaluation import parse_starts

    options = ReproduceOptions(  # every other option is a field of ReproduceOptions, of the same name
        **given,
        slurm=slurm_from(slurm_partition, slurm_time, slurm_cpus),
        steps=parse_steps(steps),
        starts=parse_starts(starts),
        benchmark_version=int(benchmark_version),
    )
    outcome, paths = reproduce(data, out, options)
    if not options.quiet:
        click.echo(f"{len(outcome.done)} runs trained, {len(outcome.skipped)} already finished", err=True)
    click.echo(paths[0].read_text(encoding="utf-8"), nl=False)
    if not options.quiet:
        click.echo("wrote " + ", ".join(str(p) for p in paths), err=True)
