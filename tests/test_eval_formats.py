"""``lar eval --table csv|json``: the md table's rows and numbers for spreadsheets and scripts."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import re

import pytest

from lar_cli.evaluation import build_table, evaluate_runs, render_tables
from lar_cli.methods import Group
from tests.conftest import run_cli
from tests.evalkit import make_run, toy_grid


@pytest.fixture
def runs(tmp_path, toy_methods):
    """Template runs of two seeds (walking right and left) and one chance run on a toy grid."""
    data = toy_grid(tmp_path / "g.h5", seed=2, n_test=12, T=4)
    for seed in (0, 1):
        make_run(tmp_path / "runs" / f"template{seed}", data, "template", seed=seed)
    make_run(tmp_path / "runs" / "chance", data, "chance")
    return tmp_path / "runs"


def _md_cells(markdown: str) -> tuple[list[str], dict[str, list[str]]]:
    """The md table's header and, per row label, its cells with the bold marks taken off."""
    lines = [line for line in markdown.splitlines() if line.startswith("|")]
    split = [[c.strip() for c in line.strip("|").split("|")] for line in lines]
    return split[0], {cells[1]: [c.replace("**", "") for c in cells[2:]] for cells in split[2:]}


def test_csv_has_the_md_headings_and_numbers(runs, tmp_path):
    markdown = run_cli("eval", runs, "--steps", "1,2,4", "--quiet").output
    run_cli("eval", runs, "--steps", "1,2,4", "--table", "csv", "--out", tmp_path / "t.csv", "--quiet")
    text = (tmp_path / "t.csv").read_text()
    assert text == run_cli("eval", runs, "--steps", "1,2,4", "--table", "csv", "--quiet").output  # --out: the same
    header, md_rows = _md_cells(markdown)
    reader = csv.DictReader(io.StringIO(text))
    columns = header[2:]
    assert reader.fieldnames == ["task", "group", "method", *(n for h in columns for n in (h, f"{h} s.e."))]
    rows = list(reader)
    assert [r["method"] for r in rows] == list(md_rows)
    assert {r["group"] for r in rows} == {Group.PASSIVE.label, Group.OURS.label} and {r["task"] for r in rows} == {
        "recognition"
    }
    for row in rows:
        for heading, shown in zip(columns, md_rows[row["method"]]):
            mean, _, se = shown.partition("±")
            assert row[heading] == mean and row[f"{heading} s.e."] == se  # chance, one seed: no s.e.
    assert rows[-1][f"{columns[0]} s.e."] != "" and rows[0][f"{columns[0]} s.e."] == ""


def test_json_is_the_records_cell_by_cell(runs):
    records = evaluate_runs([runs], steps=(1, 2, 4), quiet=True)
    cells = json.loads(run_cli("eval", runs, "--steps", "1,2,4", "--table", "json", "--quiet").output)
    table = build_table(records, (1, 2, 4))
    assert len(cells) == len(table.rows) * len(table.columns)  # no cell missing here
    for cell in cells:
        assert set(cell) >= {"group", "method", "heading", "dataset", "step", "mean", "sem", "n_seeds", "split", "task"}
        per_seed = [r["per_step"][cell["step"] - 1] for r in records if r["method"] == cell["method"]]
        n = len(per_seed)
        mean = sum(per_seed) / n
        assert cell["n_seeds"] == n and cell["mean"] == pytest.approx(mean)
        if n == 1:
            assert cell["sem"] is None
        else:
            var = sum((v - mean) ** 2 for v in per_seed) / (n - 1)
            assert cell["sem"] == pytest.approx(math.sqrt(var / n))
        assert (cell["dataset"], cell["heading"], cell["split"], cell["task"]) == ("toy", "toy", "test", "recognition")
        assert cell["moves"] == "policy" and cell["data_file"] == "g.h5"
    best = [c for c in cells if c["best"]]
    assert {c["step"] for c in best} == {1, 2, 4}
    val = json.loads(run_cli("eval", runs, "--split", "val", "--table", "json", "--quiet").output)
    assert {(c["split"], c["heading"]) for c in val} == {("val", "toy (validation)")}


def _record(method, task, per_step, seed=0, group="ours"):
    return {
        "dataset": "sun",
        "data_sha256": hashlib.sha256(b"sun").hexdigest(),
        "data_file": "sun.h5",
        "method": method,
        "label": method.title(),
        "group": group,
        "task": task,
        "seed": seed,
        "T": len(per_step),
        "per_step": per_step,
        "run": f"runs/{method}/{seed}",
    }


def test_two_tasks_make_one_csv_and_one_json_list():
    records = [
        _record("active-rnn", "recognition", [30.0, 40.0]),
        _record("look-around", "completion", [600.0, 500.0], group="lookaround"),
    ]
    rows = list(csv.DictReader(io.StringIO(render_tables(records, (2,), "csv"))))
    assert [(r["task"], r["method"], r["sun T=2"]) for r in rows] == [
        ("recognition", "Active-Rnn", "40.00"),
        ("completion", "Look-Around", "500.00"),
    ]
    cells = json.loads(render_tables(records, (2,), "json"))
    assert [(c["task"], c["method"], c["mean"]) for c in cells] == [
        ("recognition", "active-rnn", 40.0),
        ("completion", "look-around", 500.0),
    ]
    md = render_tables(records, (2,), "md")
    assert re.search(r"\*\*Look-around: completion error", md)  # md keeps a table per task
