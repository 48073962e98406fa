"""Every generated table of the documentation is what its source gives (``lar docs refresh``)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

from lar_cli import __version__
from lar_cli.app.docs import refresh_documents
from tests.conftest import REPO, run_cli
from tests.evalkit import make_run, toy_grid


def test_every_generated_table_of_readme_and_docs_is_up_to_date():
    stale = refresh_documents(REPO, check=True)
    assert not stale, f"out of date: {[str(p) for p in stale]}; run lar docs refresh"


def _record(method, label, group, task, value, seed):
    return {
        "task": task,
        "method": method,
        "label": label,
        "group": group,
        "dataset": "d",
        "data_sha256": "a" * 64,
        "data_file": "d.h5",
        "seed": seed,
        "T": 2,
        "per_step": [value, value + 10.0],
        "run": f"r/{method}/{seed}",
    }


def _repository(tmp_path, marker_options=""):
    """A repository with one results.json of two tasks and a document with a results marker."""
    records = [
        _record("look-around", "Learned", "lookaround", "completion", v, s) for s, v in enumerate((200.0, 210.0))
    ] + [_record("active-rnn", "Active RNN", "ours", "recognition", v, s) for s, v in enumerate((40.0, 44.0))]
    results = {"lar_version": "9.9", "lar_commit": "abc1234", "created": "2026-12-20T00:00:00+00:00"}
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "r.json").write_text(
        json.dumps({**results, "settings": {"steps": [1, 2], "seeds": 2}, "records": records})
    )
    doc = tmp_path / "docs" / "x.md"
    doc.write_text(f"# X\n\n<!-- results: docs/r.json{marker_options} -->\n<!-- /results -->\n\nafter\n")
    return doc


def test_a_results_table_is_written_from_its_results_json_and_a_stale_one_is_caught(tmp_path):
    doc = _repository(tmp_path, " task=completion steps=2")
    assert run_cli("docs", "refresh", "--root", tmp_path, "--check", expect=1).output.strip().endswith("out of date")
    run_cli("docs", "refresh", "--root", tmp_path)
    text = doc.read_text()
    assert "| Look-around | Learned | **215.00±5.00** |" in text  # the mean ± s.e. of 210 and 220, at T=2
    assert "Active RNN" not in text and text.endswith("<!-- /results -->\n\nafter\n")
    assert "`lar reproduce` (lar 9.9 at commit abc1234, 2026-12-20), 2 seeds" in text
    assert "up to date" in run_cli("docs", "refresh", "--root", tmp_path, "--check").output
    doc.write_text(text.replace("215.00±5.00", "215.01±5.00"))  # a hand edit
    assert refresh_documents(tmp_path, check=True) == [doc]


def test_the_line_under_a_table_names_the_commits_its_runs_were_trained_at_when_not_the_evaluating_one(tmp_path):
    doc = _repository(tmp_path, " task=recognition")
    results_path = tmp_path / "docs" / "r.json"
    results = json.loads(results_path.read_text())
    for record, commit in zip(results["records"], ("abc1234", "abc1234", "abc1234", "def5678")):
        record["trained_commit"] = commit
    results_path.write_text(json.dumps(results))
    run_cli("docs", "refresh", "--root", tmp_path)
    assert "2 seeds; runs trained at abc1234, def5678.*" in doc.read_text()
    results["records"][-1]["trained_commit"] = "abc1234"  # trained and evaluated at one commit
    results_path.write_text(json.dumps(results))
    run_cli("docs", "refresh", "--root", tmp_path)
    assert "2 seeds.*" in doc.read_text() and "trained at" not in doc.read_text()


def test_a_bad_marker_or_a_missing_results_file_is_one_line(tmp_path):
    doc = _repository(tmp_path, " colour=red")
    result = run_cli("docs", "refresh", "--root", tmp_path, expect=2)
    assert result.output.strip().splitlines() == [
        f"Error: {doc}: a results marker has colour; it takes task, steps, methods"
    ]
    doc.write_text("<!-- results: docs/none.json -->\n<!-- /results -->\n")
    result = run_cli("docs", "refresh", "--root", tmp_path, expect=2)
    assert result.output.strip().splitlines() == [
        f"Error: {tmp_path / 'docs' / 'none.json'}: not found (a marker names it)"
    ]


def test_lar_eval_results_refreshes_to_the_table_lar_eval_printed_naming_its_command(
    tmp_path, monkeypatch, toy_methods
):
    monkeypatch.chdir(tmp_path)  # paths as typed: relative ones
    data = toy_grid(tmp_path / "toy.h5")
    for seed in (0, 1):
        make_run(tmp_path / "study" / f"seed{seed}", data, "template", seed)
    printed = run_cli("eval", "study", "--split", "val", "--results", "docs/val.json", "--quiet").output
    results = json.loads((tmp_path / "docs" / "val.json").read_text())
    command = "lar eval study --split val --results docs/val.json --quiet"
    assert results["settings"] == {
        "steps": [2, 3, 5],
        "seeds": 2,
        "split": "val",
        "moves": "policy",
        "command": command,
    }
    assert {r["split"] for r in results["records"]} == {"val"} and results["lar_version"] == __version__
    doc = tmp_path / "docs" / "x.md"
    doc.write_text("<!-- results: docs/val.json -->\n<!-- /results -->\n")
    run_cli("docs", "refresh", "--root", ".")
    table = printed.split("\n", 1)[1]  # after the comment saying when lar eval made it
    assert "| toy (validation) T=2 |" in table and "- validation split: every column scores" in table
    commit = f" at commit {results['lar_commit']}" if results["lar_commit"] else ""
    made_by = (
        f"*Written by `lar docs refresh` from `docs/val.json`: `{command}` (lar {__version__}{commit},"
        f" {results['created'][:10]}), 2 seeds.*\n"
    )
    assert doc.read_text() == f"<!-- results: docs/val.json -->\n{table}\n{made_by}\n<!-- /results -->\n"


def test_lar_eval_results_that_cannot_be_written_is_one_line_naming_it(tmp_path, toy_methods):
    run = make_run(tmp_path / "run", toy_grid(tmp_path / "toy.h5"), "template")
    (tmp_path / "a-file").write_text("x")
    target = tmp_path / "a-file" / "results.json"
    result = run_cli("eval", run, "--results", target, "--quiet", expect=2)
    assert result.output.splitlines()[-1].startswith(f"Error: {target}: cannot be written (")
    assert "Traceback" not in result.output


def test_a_measures_table_is_what_the_design_check_script_printed_and_a_stale_one_is_caught(tmp_path):
    """benchmarks/design_check.py on a small file writes the figures it prints; the document's
    marked table is the table it printed (in per cent, with their mean) and names its command."""
    (tmp_path / "docs").mkdir()
    args = ["--seeds", "3", "--instances", "300", "--classes", "6", "--dim", "32", "--results", "docs/dc.json"]
    printed = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "design_check.py"), *args],
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    doc = tmp_path / "docs" / "x.md"
    doc.write_text("before\n\n<!-- measures: docs/dc.json -->\n<!-- /measures -->\n")
    run_cli("docs", "refresh", "--root", tmp_path)
    text = doc.read_text()
    printed_table = printed.strip()
    assert printed_table in text  # the table the script printed, to the digit
    rows = printed_table.splitlines()[2:]
    row_shape = re.compile(r"^\| [^|]+ \| \d+\.\d % \| \*\*\d+\.\d %\*\* \|$")  # a measure, its seed, the mean
    assert len(rows) == 8 and all(row_shape.match(row) for row in rows), rows
    assert f"`python benchmarks/design_check.py {' '.join(args)}` (lar {__version__}" in text and "1 seed." in text
    first_value = rows[0].split(" | ")[1]
    doc.write_text(text.replace(first_value, "0.0 %", 1))  # a hand edit
    assert refresh_documents(tmp_path, check=True) == [doc]
