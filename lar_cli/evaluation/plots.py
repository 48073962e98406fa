"""Accuracy against time step, one panel per data file, like the paper's plot (PNG via Agg)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lar_cli import __version__
from lar_cli.core.provenance import atomic_path, utc_now
from lar_cli.evaluation.tables import TASKS, Curve, by_task, curves, rank
from lar_cli.methods import Group


def pyplot() -> Any:
    """matplotlib's pyplot on the file-only Agg backend, imported on first use.

    Importing matplotlib takes most of a second, so only the commands that draw pay for it;
    Agg because plots are files here (no display on servers, CI or SLURM nodes).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# One line style per group, so the paper's four families and the content-blind controls read
# apart even in grey print.
_STYLE = {
    Group.PASSIVE: ("s", ":"),
    Group.RANDOM: ("^", "--"),
    Group.HEURISTIC: ("v", (0, (6, 2))),  # long dashes
    Group.PRIOR: ("D", "-."),
    Group.OURS: ("o", "-"),
    Group.TRANSFER: ("P", "-"),
    Group.REFERENCE: ("*", (0, (1, 3))),  # sparse dots
    Group.LOOKAROUND: ("o", "-"),
}


def _panel(ax: Any, dataset: str, dataset_curves: list[Curve], colours: dict[str, Any]) -> None:
    for curve in dataset_curves:
        marker, line = _STYLE.get(curve.group, ("x", "-"))
        steps = list(range(1, len(curve.cells) + 1))
        ax.errorbar(
            steps,
            [c.mean for c in curve.cells],
            yerr=[c.se or 0.0 for c in curve.cells],
            label=curve.label,
            marker=marker,
            linestyle=line,
            color=colours[curve.row],
            capsize=3,
            linewidth=1.6 if curve.group == Group.OURS else 1.1,
            markersize=5,
        )
    longest = max(len(c.cells) for c in dataset_curves)
    ax.set_xticks(range(1, longest + 1))
    ax.set_xlim(0.7, longest + 0.3)
    ax.set_title(dataset)
    ax.set_xlabel("time step t (views seen)")
    ax.grid(alpha=0.3)


DPI = 120  # of the saved PNG


def accuracy_figure(records: Sequence[dict[str, Any]]) -> Any:
    """The figure of accuracy (mean +- s.e. over seeds) against step: one panel per data file
    and split (titled as its table column: ``name (validation)`` where not all records are of
    the test split), one legend entry per row (a method, or its random moves) under the panels.

    The legend hangs below the panels, outside the figure's own area; :func:`plot_accuracy`
    saves with ``bbox_inches="tight"``, which grows the image to hold it, so no entry is cut off
    however many methods (rows of entries) and panels (width) there are.
    """
    tasks = by_task(records)
    if len(tasks) > 1:
        raise ValueError("one figure per task (plot_accuracy draws each)")
    per_dataset = curves(records)
    plt = pyplot()
    fig, axes = plt.subplots(1, len(per_dataset), figsize=(5.2 * len(per_dataset), 4.4), squeeze=False)
    methods = sorted(
        {c.row: c for cs in per_dataset.values() for c in cs}.values(), key=lambda c: rank(c.group, c.method, c.moves)
    )
    palette = plt.get_cmap("tab10")
    colours = {c.row: palette(k % 10) for k, c in enumerate(methods)}  # the same colour in every panel
    for ax, (dataset, dataset_curves) in zip(axes[0], per_dataset.items()):
        _panel(ax, dataset, dataset_curves, colours)
    axes[0][0].set_ylabel(TASKS[next(iter(tasks))].unit)
    fig.tight_layout()
    handles: dict[str, Any] = {}  # one legend entry per method across all panels
    for ax in axes[0]:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, handle)
    fig.legend(
        handles.values(),
        handles.keys(),
        loc="upper center",
        bbox_to_anchor=(0.5, 0.0),
        ncol=min(len(handles), 2 * len(per_dataset)),  # about as wide as the panels
        frameon=False,
        fontsize=9,
    )
    return fig


def plot_accuracy(records: Sequence[dict[str, Any]], out: str | Path) -> list[Path]:
    """Write the PNG of :func:`accuracy_figure` for each task of ``records``: the first (recognition
    where there is one) to ``out``, another to ``OUT-<task>.png``; they record lar's version and
    the runs they show."""
    out = Path(out)
    return [
        _save_figure(task_records, out if k == 0 else out.with_name(f"{out.stem}-{task}{out.suffix}"))
        for k, (task, task_records) in enumerate(by_task(records).items())
    ]


def _save_figure(records: Sequence[dict[str, Any]], out: Path) -> Path:
    fig = accuracy_figure(records)
    runs = sorted({r["run"] for r in records})
    meta = {
        "Software": f"lar {__version__}",
        "Description": json.dumps({"created": utc_now(), "groups": [group.value for group in Group], "runs": runs}),
    }
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI, metadata=meta, bbox_inches="tight")
    pyplot().close(fig)
    return out
