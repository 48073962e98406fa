"""Turning per-run evaluation records into the paper's Table 1 (Markdown, LaTeX, CSV or JSON).

Records are grouped by data file (its sha256) and method; a cell is the mean over the seeds with
its standard error (sample standard deviation / sqrt(n), shown when there are two or more seeds).
Rows come in the registry's order inside the groups the methods declare, in the groups' order
(:class:`~lar_cli.methods.Group`: the paper's four, the content-blind controls, ...); one column
per data file and T, only for T up to the longest episode trained on that file; the best value
of each column is bold. A column is headed by the file's dataset name; where two files share
that name (``lar prepare sun360`` names every file ``sun360``: other features or another test
set), by ``name (file name)`` too, so they are neither averaged nor mistaken for one another
(:func:`data_headings`).

The paper's text allows two readings of its T=2 and T=3 columns: read off runs trained for the
dataset's T, or from runs trained for that T (``lar reproduce --per-T``). A cell here reads the
runs trained for exactly its T where there are any, else the longest-trained ones, and the table
says under it which reading every column got (:func:`reading`).

A record scored on the validation split (``lar eval --split val``) is never averaged with one of
the test split: the split is part of a column's key, and a table that is not all test results
heads its columns ``name (validation)`` (and ``name (test)``) and says so under the table. A row
of random moves (``lar eval --moves random``) is a row of its own beside the method's, labelled
"... (random moves)"; so is a variant, the runs of a method trained with other options than its
defaults (``lar train --set teacher=3``), labelled "... (teacher=3)" (:func:`row_label`).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from lar_cli import __version__
from lar_cli.core.errors import LarError
from lar_cli.core.provenance import utc_now
from lar_cli.methods import Group, method_names


def known_group(key: str) -> Group | None:
    """The :class:`~lar_cli.methods.Group` a record's group key names, or None (a group no
    method has any more: its rows come last, headed by the key, and may be a column's best)."""
    try:
        return Group(key)
    except ValueError:
        return None


def group_label(key: str) -> str:
    """How the table heads a record's group."""
    group = known_group(key)
    return group.label if group else key


def ranked(key: str) -> bool:
    """Whether a row of the group can be its column's best (a reference row is shown, never ranked)."""
    group = known_group(key)
    return group is None or group.ranked


@dataclass(frozen=True)
class Task:
    """What a table's cells measure: its name in a caption, its unit, which way is better."""

    caption: str
    unit: str
    higher_is_better: bool


# The tasks in the order their tables come; a record without a task predates look-around.
TASKS = {
    "recognition": Task("Recognition", "accuracy (%)", True),
    "completion": Task("Look-around", "completion error (MSE x 1000, lower is better)", False),
}


# How a column heading names the split its cells were scored on (only where not all are test).
SPLIT_WORDS = {"test": "test", "val": "validation"}
FORMATS = ("md", "latex", "csv", "json")
RANDOM_MOVES_LABEL = " (random moves)"  # appended to the row label of a --moves random row


def task_of(record: dict[str, Any]) -> str:
    return record.get("task", "recognition")


def split_of(record: dict[str, Any]) -> str:
    """The split a record was scored on; records written before they said are of the test split."""
    return record.get("split", "test")


def moves_of(record: dict[str, Any]) -> str:
    """Whose moves a record's episodes took: "policy" (the method's own) or "random" (``--moves
    random``); records written before they said took the policy's."""
    return record.get("moves", "policy")


def options_of(record: dict[str, Any]) -> str:
    """The options a record's runs were trained with where not their method's defaults, as
    ``key=value, key=value`` ("" for the defaults); records written before they said are ""."""
    return record.get("options", "")


def row_label(label: str, options: str = "", moves: str = "policy") -> str:
    """A row's label: the method's, `` (options)`` for a variant, then `` (random moves)`` for a
    row of random moves: ``Active RNN (teacher=3) (random moves)``."""
    return label + (f" ({options})" if options else "") + (RANDOM_MOVES_LABEL if moves == "random" else "")


def by_task(records: Sequence[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """The records of each task, in :data:`TASKS` order (only tasks that have records)."""
    grouped = {task: [r for r in records if task_of(r) == task] for task in TASKS}
    unknown = sorted({task_of(r) for r in records} - set(TASKS))
    if unknown:
        raise LarError(f"records of an unknown task: {', '.join(unknown)}")
    return {task: rs for task, rs in grouped.items() if rs}


@dataclass(frozen=True)
class Cell:
    """Mean accuracy (percent) over ``n`` seeds and its standard error (None with one seed)."""

    mean: float
    se: float | None
    n: int

    def text(self) -> tuple[str, str]:
        """(mean, s.e.) as printed, two decimals; the s.e. is '' for a single seed."""
        return f"{self.mean:.2f}", "" if self.se is None else f"{self.se:.2f}"


def mean_se(values: Sequence[float]) -> Cell:
    """The mean and the standard error of the mean of a few per-seed values."""
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return Cell(mean, None, n)
    var = sum((v - mean) ** 2 for v in values) / (n - 1)
    return Cell(mean, math.sqrt(var / n), n)


@dataclass
class Curve:
    """One method on one data file: a cell per step 1..T (T = the longest run of the group)."""

    method: str
    label: str
    group: str
    dataset: str  # the column heading of the data file (data_headings)
    cells: list[Cell]
    runs: list[str] = field(default_factory=list)
    trained_T: list[int] = field(default_factory=list)  # per step: the T its cell's runs were trained for
    moves: str = "policy"  # "random": the method's recogniser shown random moves, a row of its own
    options: str = ""  # a variant's options (options_of), a row of its own; "": the defaults

    @property
    def row(self) -> tuple[str, str, str]:
        """What tells rows apart: the method, whose moves, and its runs' options."""
        return self.method, self.moves, self.options


def _check_unique(records: Iterable[dict[str, Any]]) -> None:
    """Two runs of one method, options, seed and T on the very same data file (and split, and
    moves) would count one seed twice."""
    seen: dict[tuple, str] = {}
    for r in records:
        key = (r["data_sha256"], split_of(r), r["method"], moves_of(r), options_of(r), r["seed"], r["T"])
        if key in seen:
            method = f"{r['method']} ({options_of(r)})" if options_of(r) else r["method"]
            raise LarError(
                f"runs {seen[key]} and {r['run']} are both {method} on {r['dataset']} with seed"
                f" {r['seed']} and T={r['T']} on the same data file ({r['data_file']}); pass only one of them"
            )
        seen[key] = r["run"]


def data_headings(records: Iterable[dict[str, Any]]) -> dict[str, str]:
    """Per data file (sha256, in order of first appearance), its column heading and panel title.

    The dataset name alone where no other file has it (today's tables unchanged); else
    ``name (file name)``, and ``name (file name, first 8 hex of the sha256)`` where even the file
    names coincide: a reader must be able to tell which file every column was read on.
    """
    files: dict[str, tuple[str, str]] = {}
    for r in records:
        files.setdefault(r["data_sha256"], (r["dataset"], r["data_file"]))
    names = Counter(dataset for dataset, _ in files.values())
    pairs = Counter(files.values())
    headings = {}
    for digest, (dataset, file) in files.items():
        if names[dataset] == 1:
            headings[digest] = dataset
        elif pairs[(dataset, file)] == 1:
            headings[digest] = f"{dataset} ({file})"
        else:
            headings[digest] = f"{dataset} ({file}, {digest[:8]})"
    return headings


def column_headings(records: Iterable[dict[str, Any]]) -> dict[tuple[str, str], str]:
    """Per (data file sha256, split), in order of first appearance, its column heading: the
    file's :func:`data_headings` where every record is of the test split (today's tables
    unchanged), else that and the split, ``sun360 (validation)``, ``sun360 (test)``, so a
    validation result is never read as a test result nor averaged with one."""
    records = list(records)
    files = data_headings(records)
    keys = list(dict.fromkeys((r["data_sha256"], split_of(r)) for r in records))
    if all(split == "test" for _, split in keys):
        return {key: files[key[0]] for key in keys}
    return {(digest, split): f"{files[digest]} ({SPLIT_WORDS.get(split, split)})" for digest, split in keys}


def rank(group: str, method: str, moves: str = "policy", options: str = "") -> tuple:
    """Table order: the groups' (:class:`~lar_cli.methods.Group`), then registration order;
    unknown names last, by name; a method's variants after its defaults' row, by their options
    with numbers in numeric order (``k=4`` before ``k=12``); a random-moves row right after its own."""
    names, known = method_names(), known_group(group)
    group_rank = list(Group).index(known) if known else len(Group)
    method_rank = names.index(method) if method in names else len(names)
    return group_rank, method_rank, method, options != "", natural_order(options), moves != "policy"


def natural_order(text: str) -> tuple[tuple[int, float | str], ...]:
    """A sort key of ``text`` that orders its numbers by value: its runs of digits (with a
    fraction) as numbers, the rest as text."""
    parts = re.split(r"(\d+(?:\.\d+)?)", text)
    return tuple((1, float(part)) if i % 2 else (0, part) for i, part in enumerate(parts))


def runs_for_step(records: Sequence[dict[str, Any]], t: int) -> list[dict[str, Any]]:
    """The runs one method's cell at step ``t`` reads: those trained for exactly T=t when there are
    any, else the longest-trained ones (T=2 read off a run trained for T=5)."""
    exact = [r for r in records if r["T"] == t]
    if exact:
        return exact
    longest = max(r["T"] for r in records)
    return [r for r in records if r["T"] == longest]


def curves(records: Sequence[dict[str, Any]]) -> dict[str, list[Curve]]:
    """Per data file and split (keyed by its heading, :func:`column_headings`; in order of first
    appearance), one curve per method (and per moves and options: a random-moves row and a
    variant are curves of their own) in table order."""
    _check_unique(records)
    headings = column_headings(records)
    grouped: dict[tuple[str, str, str, str], list[dict[str, Any]]] = {}
    for r in records:
        heading = headings[(r["data_sha256"], split_of(r))]
        grouped.setdefault((heading, r["method"], moves_of(r), options_of(r)), []).append(r)
    by_dataset: dict[str, list[Curve]] = {}
    for (dataset, method, moves, options), rs in grouped.items():
        steps = [runs_for_step(rs, t) for t in range(1, max(r["T"] for r in rs) + 1)]
        cells = [mean_se([r["per_step"][t] for r in read]) for t, read in enumerate(steps)]
        first = rs[0]
        trained_T = [read[0]["T"] for read in steps]
        runs = [r["run"] for r in rs]
        curve = Curve(method, first["label"], first["group"], dataset, cells, runs, trained_T, moves, options)
        by_dataset.setdefault(dataset, []).append(curve)
    for dataset_curves in by_dataset.values():
        dataset_curves.sort(key=lambda c: rank(c.group, c.method, c.moves, c.options))
    return by_dataset


@dataclass
class Table:
    """The results table: columns (data file heading, T), rows of optional cells, the bold cells."""

    columns: list[tuple[str, int]]
    rows: list[tuple[str, str, list[Cell | None]]]  # (group, label, one cell per column)
    best: set[tuple[int, int]]  # (row index, column index) of the bold cells
    runs: list[str]
    protocols: list[dict[str, Any]]
    reading: list[str] = field(default_factory=list)  # per data file: how its T columns were read
    task: str = "recognition"  # what the cells measure (TASKS)
    notes: list[str] = field(default_factory=list)  # under the reading: the split, variants, random moves
    row_keys: list[tuple[str, str, str]] = field(default_factory=list)  # per row: (method, moves, options)
    headings: dict[str, dict[str, str]] = field(default_factory=dict)  # heading -> its data file and split


def build_table(records: Sequence[dict[str, Any]], steps: Sequence[int] = (2, 3, 5)) -> Table:
    """The Table 1 layout of ``records`` (of one task); columns for each requested T <= the data
    file's run T; the best of each column (the highest accuracy, the lowest error) in bold."""
    if not records:
        raise LarError("no evaluation results to tabulate")
    tasks = list(by_task(records))
    if len(tasks) > 1:
        raise LarError(f"records of {' and '.join(tasks)} make separate tables (see render_tables)")
    better = 1.0 if TASKS[tasks[0]].higher_is_better else -1.0
    per_dataset = curves(records)
    headings = column_headings(records)
    columns = [
        (dataset, t)
        for dataset, cs in per_dataset.items()
        for t in sorted(set(steps))
        if 1 <= t <= max(len(c.cells) for c in cs)
    ]
    if not columns:
        raise LarError(f"no requested step ({', '.join(map(str, steps))}) is within the runs' T")
    keys = [(c.group, c.label, c.row) for cs in per_dataset.values() for c in cs]
    row_keys = sorted(dict.fromkeys(keys), key=lambda k: rank(k[0], *k[2]))
    lookup = {(c.dataset, c.row): c for cs in per_dataset.values() for c in cs}
    rows = []
    for group, label, row in row_keys:
        cells = []
        for dataset, t in columns:
            curve = lookup.get((dataset, row))
            cells.append(curve.cells[t - 1] if curve and t <= len(curve.cells) else None)
        rows.append((group, label, cells))
    best = set()
    for j in range(len(columns)):
        shown = {i: row[2][j].text()[0] for i, row in enumerate(rows) if row[2][j] is not None and ranked(row[0])}
        if shown:
            top = max(better * float(v) for v in shown.values())
            best |= {(i, j) for i, v in shown.items() if better * float(v) == top}
    runs = sorted({run for cs in per_dataset.values() for c in cs for run in c.runs})
    protocols = list(
        {json.dumps(r["key"]["protocol"], sort_keys=True): r["key"]["protocol"] for r in records if "key" in r}.values()
    )
    reading_lines = [
        reading(dataset, cs, [t for d, t in columns if d == dataset]) for dataset, cs in per_dataset.items()
    ]
    files = {r["data_sha256"]: (r["dataset"], r["data_file"]) for r in records}
    heading_info = {
        heading: {"dataset": files[digest][0], "data_file": files[digest][1], "data_sha256": digest, "split": split}
        for (digest, split), heading in headings.items()
    }
    return Table(
        columns,
        rows,
        best,
        runs,
        protocols,
        reading_lines,
        tasks[0],
        table_notes(records),
        [row for _, _, row in row_keys],
        heading_info,
    )


def table_notes(records: Sequence[dict[str, Any]]) -> list[str]:
    """The lines under a table that say what is not the default: which split its columns were
    scored on (none where all are of the test split), what a variant's row and a random-moves
    row are."""
    splits = set(map(split_of, records))
    lines = []
    if splits == {"val"}:
        lines.append(
            "validation split: every column scores the runs' validation instances (lar eval --split val),"
            " by the test protocol; these are not test results"
        )
    elif splits != {"test"}:
        named = ", ".join(
            f"those headed ({SPLIT_WORDS.get(s, s)}) the {SPLIT_WORDS.get(s, s)} split" for s in sorted(splits)
        )
        lines.append(f"splits: {named}; no cell averages the two")
    if any(options_of(r) for r in records):
        lines.append(
            "(key=value): runs trained with these options in place of their method's defaults (lar train"
            " --set key=value)"
        )
    if any(moves_of(r) == "random" for r in records):
        lines.append(
            "(random moves): the run's own recogniser shown seeded random moves (lar eval --moves random,"
            " --seed) in place of its policy"
        )
    return lines


def _read_off(pairs: Sequence[tuple[int, int]]) -> str:
    """(column T, trained T) pairs -> "T=2, 3 read off runs trained for T=5"."""
    by_source: dict[int, list[int]] = {}
    for column, trained in pairs:
        by_source.setdefault(trained, []).append(column)
    return " and ".join(
        f"T={', '.join(map(str, columns))} read off runs trained for T={trained}"
        for trained, columns in sorted(by_source.items(), reverse=True)
    )


def reading(dataset: str, dataset_curves: Sequence[Curve], steps: Sequence[int]) -> str:
    """One line saying where the dataset's T columns come from, naming the rows that differ:
    "sun: T=2, 3 read off runs trained for T=5", or with ``--per-T`` "sun: each column from runs
    trained for its T, except Chance, Single view: T=2, 3 read off runs trained for T=5"."""
    rows_by_text: dict[str, list[str]] = {}
    for curve in dataset_curves:
        pairs = [(t, curve.trained_T[t - 1]) for t in steps if t <= len(curve.cells) and curve.trained_T[t - 1] != t]
        rows_by_text.setdefault(_read_off(pairs), []).append(curve.label)
    own = rows_by_text.pop("", None)
    if not rows_by_text:
        return f"{dataset}: each column from runs trained for its T"
    if own is None and len(rows_by_text) == 1:
        return f"{dataset}: {next(iter(rows_by_text))}"
    parts = "; ".join(f"{', '.join(labels)}: {text}" for text, labels in rows_by_text.items())
    return f"{dataset}: each column from runs trained for its T, except {parts}" if own else f"{dataset}: {parts}"


def _provenance_line(table: Table) -> str:
    """How the table was made: lar version, time, the evaluation protocol(s), which runs."""
    return json.dumps(
        {
            "lar_version": __version__,
            "created": utc_now(),
            "protocols": table.protocols,
            "n_runs": len(table.runs),
            "runs_under": os.path.commonpath(table.runs),
        }
    )


def to_markdown(table: Table, provenance: bool = True) -> str:
    """A GitHub Markdown table; the group is named on its first row; best values in bold;
    ``provenance``: a comment above it saying how and when it was made."""
    header = ["group", "method"] + [f"{d} T={t}" for d, t in table.columns]
    lines = [f"<!-- made by lar eval: {_provenance_line(table)} -->"] if provenance else []
    lines += [
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    previous = None
    for i, (group, label, cells) in enumerate(table.rows):
        out = [group_label(group) if group != previous else "", label]
        previous = group
        out += _cell_texts(table, i, cells, "–", "±", lambda v: f"**{v}**")
        lines.append("| " + " | ".join(out) + " |")
    if table.reading or table.notes:
        lines += ["", *(f"- {line}" for line in [*table.reading, *table.notes])]
    return "\n".join(lines) + "\n"


def _cell_texts(
    table: Table, row: int, cells: list, missing: str, plus_minus: str, bold: Callable[[str], str]
) -> list[str]:
    """Row ``row``'s cells as text in one output format: mean ± s.e., each column's best in bold."""
    texts = []
    for j, cell in enumerate(cells):
        if cell is None:
            texts.append(missing)
            continue
        mean, se = cell.text()
        value = f"{mean}{plus_minus}{se}" if se else mean
        texts.append(bold(value) if (row, j) in table.best else value)
    return texts


_LATEX_SPECIAL = {
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
    "\\": r"\textbackslash{}",
}


def latex_escape(text: str) -> str:
    """Escape LaTeX's special characters in a label, dataset name or note (``--`` stays two
    hyphens, as in ``--split``, not an en dash)."""
    return "".join(_LATEX_SPECIAL.get(ch, ch) for ch in text).replace("--", "-{}-")


def to_latex(table: Table, provenance: bool = True) -> str:
    """A booktabs tabular with a multirow group column, ready to paste (needs booktabs, multirow);
    ``provenance``: a comment above it saying how and when it was made."""
    datasets = list(dict.fromkeys(d for d, _ in table.columns))
    spans = [(d, sum(1 for c in table.columns if c[0] == d)) for d in datasets]
    lines = [f"% made by lar eval: {_provenance_line(table)}"] if provenance else []
    lines += [
        r"% needs \usepackage{booktabs} and \usepackage{multirow}",
        r"\begin{tabular}{ll" + "c" * len(table.columns) + "}",
        r"\toprule",
        " & & " + " & ".join(rf"\multicolumn{{{n}}}{{c}}{{{latex_escape(d)}}}" for d, n in spans) + r" \\",
    ]
    rules, first = [], 3
    for _, n in spans:
        rules.append(rf"\cmidrule(lr){{{first}-{first + n - 1}}}")
        first += n
    lines.append(" ".join(rules))
    lines.append("Group & Method & " + " & ".join(f"$T={t}$" for _, t in table.columns) + r" \\")
    groups = list(dict.fromkeys(g for g, _, _ in table.rows))
    for group in groups:
        lines.append(r"\midrule")
        members = [(i, row) for i, row in enumerate(table.rows) if row[0] == group]
        for k, (i, (_, label, cells)) in enumerate(members):
            name = latex_escape(group_label(group))
            head = rf"\multirow{{{len(members)}}}{{*}}{{{name}}}" if k == 0 else ""
            values = _cell_texts(table, i, cells, "--", r" $\pm$ ", lambda v: rf"\textbf{{{v}}}")
            lines.append(f"{head} & {latex_escape(label)} & " + " & ".join(values) + r" \\")
    lines.append(r"\bottomrule")
    width = len(table.columns) + 2
    lines += [
        rf"\multicolumn{{{width}}}{{l}}{{\footnotesize {latex_escape(line)}}} \\"
        for line in [*table.reading, *table.notes]
    ]
    lines.append(r"\end{tabular}")
    return "\n".join(lines) + "\n"


def _heading_names(table: Table) -> list[str]:
    """The md table's heading of each column, ``sun360 T=2``."""
    return [f"{d} T={t}" for d, t in table.columns]


def to_csv(tables: Sequence[Table]) -> str:
    """The tables as one wide CSV (the csv module's quoting): a row per table row with its task,
    group and method (the md table's label), then per md column heading two columns, the mean
    and ``HEADING s.e.``, as the md table prints them (two decimals; the s.e. empty for one
    seed, both empty where the md table shows "–"). Tables of two tasks share the header: a
    task's rows leave the other's columns empty."""
    headings = list(dict.fromkeys(h for table in tables for h in _heading_names(table)))
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["task", "group", "method", *(name for h in headings for name in (h, f"{h} s.e."))])
    for table in tables:
        names = _heading_names(table)
        for group, label, cells in table.rows:
            values: dict[str, tuple[str, str]] = {h: cell.text() for h, cell in zip(names, cells) if cell is not None}
            row = [table.task, group_label(group), label]
            writer.writerow(row + [text for h in headings for text in values.get(h, ("", ""))])
    return out.getvalue()


def table_cells(table: Table) -> list[dict[str, Any]]:
    """Every cell of ``table`` as an object: task, group, method (its name), label, moves,
    options ("" for the defaults), the column's heading, dataset, data file and split, step (the
    column's T), mean, sem (None for one seed), n_seeds and best (bold in the md table). Missing
    cells are left out."""
    out = []
    for i, ((group, label, cells), (method, moves, options)) in enumerate(zip(table.rows, table.row_keys)):
        for j, ((heading, t), cell) in enumerate(zip(table.columns, cells)):
            if cell is None:
                continue
            info = table.headings.get(heading, {})
            out.append(
                {
                    "task": table.task,
                    "group": group,
                    "method": method,
                    "label": label,
                    "moves": moves,
                    "options": options,
                    "heading": heading,
                    "dataset": info.get("dataset", heading),
                    "data_file": info.get("data_file"),
                    "split": info.get("split", "test"),
                    "step": t,
                    "mean": cell.mean,
                    "sem": cell.se,
                    "n_seeds": cell.n,
                    "best": (i, j) in table.best,
                }
            )
    return out


def to_json(tables: Sequence[Table]) -> str:
    """The tables' cells (:func:`table_cells`) as one JSON list, every task's in turn."""
    return json.dumps([cell for table in tables for cell in table_cells(table)], indent=2) + "\n"


def render_tables(records: Sequence[dict[str, Any]], steps: Sequence[int], fmt: str, provenance: bool = True) -> str:
    """Every task's table of ``records`` (recognition, then look-around), one after the other;
    each but a lone recognition table says above it what its cells measure (csv and json: one
    table or list holding every task's, each row or object naming its task). ``provenance``
    False leaves out the comment that says when each was made (a document names its source)."""
    grouped = by_task(records)
    if not grouped:
        raise LarError("no evaluation results to tabulate")
    if fmt in ("csv", "json"):
        tables = [build_table(task_records, steps) for task_records in grouped.values()]
        return to_csv(tables) if fmt == "csv" else to_json(tables)
    texts = []
    for task, task_records in grouped.items():
        text = render(build_table(task_records, steps), fmt, provenance)
        if len(grouped) > 1 or task != "recognition":
            caption = f"{TASKS[task].caption}: {TASKS[task].unit}"
            text = (f"**{caption}**\n\n" if fmt == "md" else f"% {caption}\n") + text
        texts.append(text)
    return "\n".join(texts)


def render(table: Table, fmt: str, provenance: bool = True) -> str:
    """The table as 'md', 'latex', 'csv' or 'json' text (md and latex: with a ``provenance``
    comment above it)."""
    if fmt == "md":
        return to_markdown(table, provenance)
    if fmt == "latex":
        return to_latex(table, provenance)
    if fmt == "csv":
        return to_csv([table])
    if fmt == "json":
        return to_json([table])
    raise LarError(f"unknown table format '{fmt}' (choose {', '.join(FORMATS)})")
