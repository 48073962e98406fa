"""``lar eval --split val``: the validation instances scored by the test protocol, said so
wherever results are reported, never merged with test results, the test split never read."""

from __future__ import annotations

import json

import pytest

from lar_cli.core.errors import LarError
from lar_cli.data.viewgrid import open_viewgrid, write_viewgrid
from lar_cli.evaluation import build_table, evaluate_run, evaluate_runs, render_tables
from lar_cli.evaluation.plots import accuracy_figure, pyplot
from lar_cli.evaluation.tables import to_markdown
from tests.conftest import run_cli, watch_test_split
from tests.evalkit import expected_template_accuracy, make_run, toy_grid


def val_as_test(data, out):
    """A copy of ``data`` whose test split is ``data``'s validation split, so that
    :func:`expected_template_accuracy` (which counts on the test split) counts on the val one."""
    grid = open_viewgrid(data)
    splits = {name: grid.load_split(name) for name in ("train", "val")}
    write_viewgrid(out, grid.meta, splits | {"test": splits["val"]})
    return out


@pytest.mark.parametrize("with_valid", [False, True])
def test_val_scores_the_validation_instances_by_the_same_protocol(tmp_path, toy_methods, with_valid):
    data = toy_grid(tmp_path / "g.h5", seed=4, n_test=12, with_valid=with_valid)
    run = make_run(tmp_path / "run", data, "template", seed=1)  # walks left
    on_val = expected_template_accuracy(val_as_test(data, tmp_path / "val-as-test.h5"), -1, 3)
    on_test = expected_template_accuracy(data, -1, 3)
    assert on_val != pytest.approx(on_test)  # else the test could not tell the splits apart
    val = evaluate_run(run, steps=(1, 3), split="val")
    assert val["per_step"] == pytest.approx(on_val)
    assert val["split"] == "val" and val["n_instances"] == 3 and val["key"]["split"] == "val"
    test = evaluate_run(run, steps=(1, 3))
    assert test["per_step"] == pytest.approx(on_test) and test["split"] == "test" and "split" not in test["key"]
    # cached beside each other: neither overwrites the other
    assert json.loads((run / "eval.val.json").read_text())["per_step"] == pytest.approx(on_val)
    assert json.loads((run / "eval.json").read_text())["per_step"] == pytest.approx(on_test)
    assert evaluate_run(run, split="val")["per_step"] == pytest.approx(on_val)
    with pytest.raises(LarError, match="test or the val split"):
        evaluate_run(run, split="train")


def test_val_never_reads_the_test_split(tmp_path, toy_methods, monkeypatch):
    data = toy_grid(tmp_path / "g.h5", with_valid=True)
    make_run(tmp_path / "runs" / "a", data, "template")
    make_run(tmp_path / "runs" / "b", data, "chance")
    touched = watch_test_split(monkeypatch)
    out = run_cli("eval", tmp_path / "runs", "--split", "val", "--plot", tmp_path / "val.png", "--quiet").output
    assert touched == [], f"--split val read the test split: {touched}"
    assert "(validation) T=2" in out and "- validation split:" in out
    run_cli("eval", tmp_path / "runs", "--quiet")  # the guard does see what the test split's evaluation reads
    assert touched


def test_test_and_val_results_of_the_same_runs_are_never_merged(tmp_path, toy_methods):
    data = toy_grid(tmp_path / "g.h5", seed=4, n_test=12)
    for seed in (0, 1):
        make_run(tmp_path / "runs" / f"t{seed}", data, "template", seed=seed)
    test = evaluate_runs([tmp_path / "runs"], quiet=True)
    val = evaluate_runs([tmp_path / "runs"], split="val", quiet=True)
    assert {r["split"] for r in test} == {"test"} and {r["split"] for r in val} == {"val"}
    table = build_table(test + val, (2, 3))  # the same runs and data file twice: no duplicate refused
    assert table.columns == [("toy (test)", 2), ("toy (test)", 3), ("toy (validation)", 2), ("toy (validation)", 3)]
    rows = {label: cells for _, label, cells in table.rows}
    for label, method in (("Template (test)", "template"), ("Template first view (test)", "template-first")):
        for j, (records, t) in enumerate([(test, 2), (test, 3), (val, 2), (val, 3)]):
            cell = rows[label][j]
            per_seed = [r["per_step"][t - 1] for r in records if r["method"] == method]
            assert cell.n == 2 and cell.mean == pytest.approx(sum(per_seed) / 2)
    assert rows["Template (test)"][1].mean != pytest.approx(rows["Template (test)"][3].mean)
    text = render_tables(test + val, (2, 3), "md")
    assert "- splits: those headed (test) the test split, those headed (validation) the validation split" in text
    fig = accuracy_figure(test + val)
    assert [ax.get_title() for ax in fig.axes] == ["toy (test)", "toy (validation)"]
    pyplot().close(fig)


def test_a_test_table_is_what_it_was(tmp_path, toy_methods):
    """The new record fields change nothing of a test table: records without them (as cached
    before) make the very same table, with no split in its headings and no note under it."""
    data = toy_grid(tmp_path / "g.h5")
    make_run(tmp_path / "runs" / "a", data, "template")
    records = evaluate_runs([tmp_path / "runs"], quiet=True)
    assert {(r["split"], r["moves"]) for r in records} == {("test", "policy")}
    old = [{k: v for k, v in r.items() if k not in ("split", "moves")} for r in records]
    new_text, old_text = (to_markdown(build_table(rs, (2, 3))).splitlines() for rs in (records, old))
    assert new_text[1:] == old_text[1:]  # the first line is the provenance comment, with the time
    assert "toy (test)" not in "\n".join(new_text) and not any("split" in line for line in new_text[1:])
    val = evaluate_runs([tmp_path / "runs"], split="val", quiet=True)
    fig = accuracy_figure(val)
    assert fig.axes[0].get_title() == "toy (validation)"
    pyplot().close(fig)
    latex = render_tables(val, (2, 3), "latex")
    assert r"\multicolumn{2}{c}{toy (validation)}" in latex and "validation split: every column" in latex


@pytest.mark.parametrize("option, value", [("--split", "train"), ("--moves", "sideways"), ("--table", "xlsx")], ids=str)
def test_bad_values_are_refused_by_click_in_one_line(tmp_path, toy_methods, option, value):
    run = make_run(tmp_path / "run", toy_grid(tmp_path / "g.h5"), "template")
    result = run_cli("eval", run, option, value, expect=2)
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and option in lines[0] and value in lines[0] and "Traceback" not in result.output
