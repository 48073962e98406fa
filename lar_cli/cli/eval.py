"""``lar eval RUN_DIR...``: score finished runs on their test split (or, ``--split val``, their
validation split) and print Table 1; ``--results FILE`` keeps the records for ``lar docs refresh``."""

from __future__ import annotations

import click

from lar_cli.cli.common import command_line, device_option, quiet_option
from lar_cli.core.errors import LarError
from lar_cli.core.provenance import write_text_atomic


def parse_steps(text: str) -> tuple[int, ...]:
    """``--steps 2,3,5`` as a tuple of positive ints."""
    try:
        steps = tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise LarError(f"--steps must be comma-separated numbers such as 2,3,5, not '{text}'") from None
    if not steps or min(steps) < 1:
        raise LarError(f"--steps needs step numbers >= 1, not '{text}'")
    return steps


@click.command("eval")
@click.argument("run_dirs", nargs=-1, required=True, type=click.Path())
@click.option("--steps", default="2,3,5", show_default=True, help="Table columns: accuracy after these steps.")
@click.option(
    "--starts",
    default="all",
    show_default=True,
    help="Start poses per instance: all, spread (every 2nd elevation and azimuth) or a number K of seeded random starts.",
)
@click.option(
    "--split",
    type=click.Choice(["test", "val"]),
    default="test",
    show_default=True,
    help="The split scored: the test split, or the validation split by the same protocol (the test split is then never read).",
)
@click.option(
    "--moves",
    type=click.Choice(["policy", "random"]),
    default="policy",
    show_default=True,
    help="random: each run's own recogniser shown seeded random moves (--seed) instead of its policy, rows"
    " labelled '(random moves)'; the control that shows whether a policy reads its views.",
)
@click.option("--sample", is_flag=True, help="Sample moves from learned policies instead of taking the arg-max.")
@click.option("--seed", default=0, show_default=True, help="Seed of random starts and of random or sampled moves.")
@click.option(
    "--table",
    "fmt",
    type=click.Choice(["md", "latex", "csv", "json"]),
    default="md",
    show_default=True,
    help="Markdown, LaTeX, CSV (one row per table row, a mean and an s.e. column per md column) or JSON (one object per cell).",
)
@click.option("--plot", type=click.Path(dir_okay=False), help="Also write accuracy against step to this PNG.")
@click.option(
    "--out",
    type=click.Path(dir_okay=False),
    metavar="FILE",
    help="A file: write the table (as --table says) there instead of printing it.",
)
@click.option(
    "--results",
    type=click.Path(dir_okay=False),
    metavar="FILE",
    help="Also write the records and this command line to this results.json, which a document's"
    " results marker names for lar docs refresh to render the table from.",
)
@device_option("the rollouts")
@click.option(
    "--data",
    type=click.Path(dir_okay=False),
    help="The runs' data file where it has moved: stands in for each run whose recorded file is missing"
    " or has this file's sha256 (a run's file with another sha256 is refused).",
)
@click.option(
    "--jobs",
    "n_jobs",
    type=click.IntRange(1),
    default=1,
    show_default=True,
    help="Runs evaluated at once, each in its own process.",
)
@quiet_option
def command(
    run_dirs: tuple[str, ...],
    steps: str,
    starts: str,
    split: str,
    moves: str,
    sample: bool,
    seed: int,
    fmt: str,
    plot: str | None,
    out: str | None,
    results: str | None,
    device: str,
    data: str | None,
    n_jobs: int,
    quiet: bool,
) -> None:
    """Evaluate RUN_DIRS (run directories, or folders holding them) and print the results table.

    Results are cached in each run directory and reused until the protocol or checkpoint changes.
    Rows of readout methods (e.g. random-average) come with the runs they read. Runs trained with
    other options than their method's defaults make rows of their own, "Active RNN (teacher=3)".
    Runs are grouped by data file: runs on two files of one dataset name get a column each, headed
    by the file name.
    A validation table (--split val) heads its columns "name (validation)" and says so under it.

    \b
    Examples:
      lar eval runs/la0                                  # one run
      lar eval runs/ --table latex --out table1.tex      # every run under runs/, as LaTeX
      lar eval runs/ --steps 1,2,3,4,5 --plot acc.png    # and accuracy against step
      lar eval runs/ --jobs 2                            # two runs at a time
      lar eval runs/la0 --data /new/place/sun360.h5      # the data file has moved
      lar eval runs/ --split val                         # scored on validation, not test
      lar eval runs/ --moves random                      # each recogniser shown random moves
      lar eval runs/ --table csv --out table1.csv        # for a spreadsheet
      lar eval runs/ --results docs/results/mine.json    # for a results marker of a document
    """
    from lar_cli.evaluation import evaluate_runs, parse_starts, render_tables  # torch: only when run

    columns = parse_steps(steps)
    records = evaluate_runs(
        run_dirs,
        columns,
        parse_starts(starts),
        not sample,
        seed,
        device,
        quiet,
        n_jobs,
        data=data,
        split=split,
        moves=moves,
    )
    text = render_tables(records, columns, fmt)
    if out:
        write_text_atomic(out, text)
    else:
        click.echo(text, nl=False)
    if results:
        from lar_cli.evaluation.results import eval_settings, write_results_file

        settings = eval_settings(records, columns, split, moves, command_line(click.get_current_context()))
        write_results_file(results, records, settings)
    if plot:
        from lar_cli.evaluation.plots import plot_accuracy

        plot_accuracy(records, plot)
