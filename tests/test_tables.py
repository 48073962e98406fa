"""Table 1 from evaluation records: grouping over seeds, s.e., columns, bold, Markdown, LaTeX, plot."""

from __future__ import annotations

import hashlib
import re

import numpy as np
import pytest

from lar_cli.core.errors import LarError
from lar_cli.evaluation.tables import build_table, mean_se, row_label, to_latex, to_markdown
from lar_cli.methods import Group
from tests.conftest import run_cli
from tests.evalkit import expected_template_accuracy, make_run, toy_grid


def _record(method, seed, per_step, dataset="sun", group="ours", label=None, file=None):
    """An evaluation record; ``file`` (default DATASET.h5) names its data file, whose sha256 here
    is that of the dataset and file name, so records of one (dataset, file) share a data file."""
    file = file or f"{dataset}.h5"
    return {
        "dataset": dataset,
        "data_sha256": hashlib.sha256(f"{dataset}/{file}".encode()).hexdigest(),
        "data_file": file,
        "method": method,
        "label": label or method.title(),
        "group": group,
        "seed": seed,
        "T": len(per_step),
        "per_step": per_step,
        "run": f"runs/{dataset}/{method}/{seed}",
    }


def _rows(markdown: str) -> dict[str, list[str]]:
    """Markdown body rows by method label: the cells after the group and label columns."""
    rows = {}
    for line in markdown.splitlines()[3:]:
        if not line.startswith("|"):
            continue  # the reading of the T columns, under the table
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows[cells[1]] = cells[2:]
    return rows


def test_mean_and_standard_error_over_seeds():
    values = [50.0, 52.5, 54.0, 49.0]
    cell = mean_se(values)
    assert cell.mean == pytest.approx(np.mean(values))
    assert cell.se == pytest.approx(np.std(values, ddof=1) / np.sqrt(len(values)))
    assert mean_se([40.0]).se is None and mean_se([40.0]).text() == ("40.00", "")


def test_layout_groups_columns_bold_and_missing_cells():
    records = [
        _record("template", 0, [30.0, 50.0, 60.0, 61.0, 70.0]),
        _record("template", 1, [32.0, 54.0, 62.0, 63.0, 72.0]),
        _record("chance", 0, [14.0] * 5, group="passive", label="Chance"),
        _record("prior-x", 0, [20.0, 52.0, 60.0, 40.0, 41.0], group="prior", label="Prior X"),
        _record("template", 0, [40.0, 45.0, 46.0], dataset="germs"),
        _record("chance", 0, [1.0] * 3, dataset="germs", group="passive", label="Chance"),
    ]
    table = build_table(records, steps=(2, 3, 5))
    assert table.columns == [("sun", 2), ("sun", 3), ("sun", 5), ("germs", 2), ("germs", 3)]
    assert [label for _, label, _ in table.rows] == ["Chance", "Prior X", "Template"]  # group order
    md = to_markdown(table)
    rows = _rows(md)
    assert rows["Template"] == ["**52.00±2.00**", "**61.00±1.00**", "**71.00±1.00**", "**45.00**", "**46.00**"]
    assert rows["Prior X"] == ["**52.00**", "60.00", "41.00", "–", "–"]  # a tie shares the bold; no germs run
    assert rows["Chance"][0] == "14.00"
    assert md.splitlines()[0].startswith("<!-- made by lar eval:") and '"n_runs": 6, "runs_under": "runs"' in md


def test_a_group_is_headed_ordered_and_ranked_as_its_declaration_says():
    """Group (lar_cli.methods) is the one declaration; a key no Group has any more (an old
    record's) is headed by itself, comes last and is ranked."""
    records = [
        _record("retired", 0, [90.0, 90.0], group="gone", label="Retired"),
        _record("oracle", 0, [99.0, 99.0], group=Group.REFERENCE.value, label="Oracle"),
        _record("template", 0, [50.0, 60.0]),
        _record("chance", 0, [14.0, 14.0], group=Group.PASSIVE.value, label="Chance"),
    ]
    md = to_markdown(build_table(records, steps=(2,)), provenance=False)
    body = [[c.strip() for c in line.strip("|").split("|")] for line in md.splitlines()[2:] if line.startswith("|")]
    assert body == [
        [Group.PASSIVE.label, "Chance", "14.00"],
        [Group.OURS.label, "Template", "60.00"],
        [Group.REFERENCE.label, "Oracle", "99.00"],  # never the best: no method could run it
        ["gone", "Retired", "**90.00**"],
    ]


def test_columns_stop_at_the_dataset_T_and_duplicates_are_refused():
    table = build_table([_record("a", 0, [1.0, 2.0]), _record("a", 1, [3.0, 4.0])], steps=(1, 2, 3, 5))
    assert table.columns == [("sun", 1), ("sun", 2)]
    with pytest.raises(LarError, match="both a on sun with seed 0"):
        build_table([_record("a", 0, [1.0, 2.0]), _record("a", 0, [3.0, 4.0])])
    with pytest.raises(LarError, match="no requested step"):
        build_table([_record("a", 0, [1.0])], steps=(2,))


def test_a_variant_is_a_row_of_its_own_after_the_defaults_and_an_old_record_reads_as_the_defaults():
    def record(seed, value, options="", moves="policy"):
        row = _record("active-rnn", seed, [1.0, value], label=row_label("Active RNN", options, moves))
        return {**row, "options": options, "moves": moves, "run": f"{row['run']}/{options}/{moves}"}

    old = [_record("active-rnn", seed, [1.0, 40.0 + seed], label="Active RNN") for seed in (0, 1)]  # no options
    table = build_table(old, steps=(2,))
    assert table.row_keys == [("active-rnn", "policy", "")] and table.notes == []
    assert to_markdown(table, False) == to_markdown(build_table([record(0, 40.0), record(1, 41.0)], (2,)), False)
    variants = [record(0, 70.0, "teacher=3"), record(0, 30.0, "teacher=3", "random"), record(0, 60.0, "lr=0.1")]
    table = build_table([*variants, *old, record(0, 20.0, moves="random")], steps=(2,))
    assert [label for _, label, _ in table.rows] == [
        "Active RNN",
        "Active RNN (random moves)",
        "Active RNN (lr=0.1)",
        "Active RNN (teacher=3)",
        "Active RNN (teacher=3) (random moves)",
    ]
    assert [cells[0].mean for _, _, cells in table.rows] == [40.5, 20.0, 60.0, 70.0, 30.0]
    assert table.row_keys[3] == ("active-rnn", "policy", "teacher=3") and table.best == {(3, 0)}
    assert any(note.startswith("(key=value): runs trained with these options") for note in table.notes)
    with pytest.raises(LarError, match=r"both active-rnn \(teacher=3\) on sun with seed 0"):
        build_table([record(0, 70.0, "teacher=3"), {**record(0, 71.0, "teacher=3"), "run": "elsewhere"}])


def test_variants_that_differ_in_a_number_sort_by_its_value():
    runs = [
        {**_record("active-rnn", 0, [1.0, 50.0], label=f"Active RNN (k={k})"), "options": f"k={k}", "run": f"r{k}"}
        for k in (16, 4, 12, 8, 0.5)
    ]
    table = build_table(runs, steps=(2,))
    assert [label for _, label, _ in table.rows] == [f"Active RNN (k={k})" for k in (0.5, 4, 8, 12, 16)]


def test_latex_is_booktabs_with_multirow_groups_and_escapes():
    records = [_record("template", s, [10.0 + s, 20.0 + s], dataset="toy_set") for s in range(3)]
    records += [_record("chance", 0, [5.0, 5.0], dataset="toy_set", group="passive", label="Chance & co")]
    latex = to_latex(build_table(records, steps=(1, 2)))
    assert r"\begin{tabular}{llcc}" in latex and latex.rstrip().endswith(r"\end{tabular}")
    assert r"\multicolumn{2}{c}{toy\_set}" in latex and r"\cmidrule(lr){3-4}" in latex
    assert r"\multirow{1}{*}{Passive} & Chance \& co & 5.00 & 5.00 \\" in latex
    assert r"\textbf{11.00 $\pm$ 0.58}" in latex
    for line in latex.splitlines():
        if line.endswith(r"\\") and r"\multicolumn" not in line:
            assert len(re.split(r"(?<!\\)&", line)) == 4  # group, method and one cell per column
    assert latex.count(r"\midrule") == 2 and r"\toprule" in latex and r"\bottomrule" in latex


def test_lar_eval_end_to_end(tmp_path, toy_methods):
    a = toy_grid(tmp_path / "a.h5", seed=1, dataset="toy-a", T=3)
    b = toy_grid(tmp_path / "b.h5", seed=2, dataset="toy-b", T=2)
    for seed in range(3):
        make_run(tmp_path / "runs" / f"a-t{seed}", a, "template", seed)
    make_run(tmp_path / "runs" / "a-c", a, "chance")
    make_run(tmp_path / "runs" / "b-t", b, "template", T=2)
    out = run_cli("eval", tmp_path / "runs", "--quiet").output
    rows = _rows(out)
    per_seed = [expected_template_accuracy(a, 1 if s % 2 == 0 else -1, 3)[2] for s in range(3)]
    mean, se = mean_se(per_seed).text()
    assert rows["Template (test)"][1].strip("*") == f"{mean}±{se}"  # toy-a, T=3
    assert len(rows["Template (test)"]) == 3  # toy-a T=2, T=3, toy-b T=2 (no T=5 anywhere)
    assert rows["Template first view (test)"][2] != "–"  # the readout row came with the runs
    cache = tmp_path / "runs" / "a-t0" / "eval.json"
    stamp = cache.stat().st_mtime_ns
    tex, png = tmp_path / "t.tex", tmp_path / "acc.png"
    run_cli("eval", tmp_path / "runs", "--table", "latex", "--out", tex, "--plot", png)
    assert cache.stat().st_mtime_ns == stamp  # cached: not evaluated again
    assert tex.read_text().startswith("% made by lar eval") and r"\multirow" in tex.read_text()
    assert '"starts": "all"' in tex.read_text().splitlines()[0]  # the protocol is recorded
    import matplotlib.image

    assert matplotlib.image.imread(png).shape[2] in (3, 4)


def test_a_column_reads_the_runs_trained_for_its_T_and_the_table_says_which():
    def runs(method, per_step, T_label, **kw):
        records = [_record(method, s, [v + s for v in per_step], **kw) for s in (0, 1)]
        for r in records:
            r["run"] += T_label
        return records

    long, short = runs("active", [10.0, 20.0, 30.0], "T3"), runs("active", [11.0, 25.0], "T2")
    passive = runs("chance", [5.0] * 3, "T3", group="passive", label="Chance")
    read_off = build_table(long + passive, steps=(2, 3))
    assert read_off.reading == ["sun: T=2 read off runs trained for T=3"]
    assert _rows(to_markdown(read_off))["Active"][0].strip("*") == "20.50±0.50"
    per_T = build_table(long + short + passive, steps=(2, 3))
    rows = _rows(to_markdown(per_T))
    assert rows["Active"][0].strip("*") == "25.50±0.50"  # the T=2 runs' own last step, not the T=3 runs'
    assert rows["Active"][1].strip("*") == "30.50±0.50"
    reading = "sun: each column from runs trained for its T, except Chance: T=2 read off runs trained for T=3"
    assert per_T.reading == [reading] and to_markdown(per_T).rstrip().endswith(f"- {reading}")
    assert rf"\multicolumn{{4}}{{l}}{{\footnotesize {reading}}} \\" in to_latex(per_T)
    mixed = build_table(long + short, steps=(1, 2))  # no T=1 run: that column is read off T=3
    assert mixed.reading == ["sun: T=1 read off runs trained for T=3"]
    only_own = build_table(long + short, steps=(2, 3))
    assert only_own.reading == ["sun: each column from runs trained for its T"]


def test_runs_on_two_files_of_one_dataset_name_get_a_column_each():
    records = [
        _record("template", 0, [10.0, 20.0], dataset="sun360", file="hog2.h5"),
        _record("template", 1, [12.0, 22.0], dataset="sun360", file="hog2.h5"),
        _record("template", 0, [50.0, 70.0], dataset="sun360", file="r3.h5"),  # same seed, another file
        _record("template", 0, [5.0, 6.0], dataset="germs"),
    ]
    table = build_table(records, steps=(2,))
    assert table.columns == [("sun360 (hog2.h5)", 2), ("sun360 (r3.h5)", 2), ("germs", 2)]
    assert _rows(to_markdown(table))["Template"] == [
        "**21.00±1.00**",
        "**70.00**",
        "**6.00**",
    ]  # never both files in one cell
    assert [line.split(":")[0] for line in table.reading] == ["sun360 (hog2.h5)", "sun360 (r3.h5)", "germs"]
    assert r"\multicolumn{1}{c}{sun360 (hog2.h5)}" in to_latex(table)
    from lar_cli.evaluation.plots import accuracy_figure

    assert [ax.get_title() for ax in accuracy_figure(records).axes] == [heading for heading, _ in table.columns]
    with pytest.raises(LarError, match=r"both template on sun360 with seed 0 and T=2 on the same data file \(r3.h5\)"):
        build_table(records + [_record("template", 0, [1.0, 2.0], dataset="sun360", file="r3.h5")])


def test_files_of_one_name_are_told_apart_by_their_sha256():
    one, other = (_record("a", 0, [v], dataset="sun360", file="x.h5") for v in (1.0, 2.0))
    other["data_sha256"] = "1a2b3c4d" + "0" * 56  # the same file name in another folder
    table = build_table([one, other], steps=(1,))
    assert [heading for heading, _ in table.columns] == [
        f"sun360 (x.h5, {one['data_sha256'][:8]})",
        "sun360 (x.h5, 1a2b3c4d)",
    ]


def _methods(n_datasets: int, n_methods: int) -> list[dict]:
    """One seed of ``n_methods`` methods (labels as long as the registry's) on each of ``n_datasets``."""
    return [
        _record(
            f"method-{m:02d}", 0, [10.0 + m, 20.0 + m, 30.0 + m], dataset=f"set{d}", label=f"Lookahead active RNN {m}"
        )
        for d in range(n_datasets)
        for m in range(n_methods)
    ]


def _saved_area(fig, png_size: tuple[int, int]):
    """The part of ``fig`` (drawn at the PNG's dpi) that the saved PNG shows, in pixels: the
    canvas, or, saved with bbox_inches="tight", the tight bounding box of all that is drawn plus
    savefig's padding; the PNG's size tells which, and must match it."""
    import matplotlib

    pad = matplotlib.rcParams["savefig.pad_inches"]
    tight = fig.get_tightbbox(fig.canvas.get_renderer()).padded(pad).transformed(fig.dpi_scale_trans)
    for area in (fig.bbox, tight):
        if png_size == pytest.approx((area.width, area.height), abs=2):
            return area
    pytest.fail(f"a PNG of {png_size} is neither the canvas {fig.bbox.size} nor the tight box {tight.size}")


@pytest.mark.parametrize(("n_datasets", "n_methods"), [(1, 4), (2, 13)])
def test_the_saved_plot_shows_every_method_in_its_legend(tmp_path, n_datasets, n_methods):
    from PIL import Image

    from lar_cli.evaluation.plots import DPI, accuracy_figure, plot_accuracy

    records = _methods(n_datasets, n_methods)
    (png,) = plot_accuracy(records, tmp_path / "acc.png")
    png_size = Image.open(png).size
    fig = accuracy_figure(records)
    fig.set_dpi(DPI)
    fig.canvas.draw()
    shown = _saved_area(fig, png_size)
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == [r["label"] for r in records[:n_methods]]
    for text in legend.get_texts():
        box = text.get_window_extent(fig.canvas.get_renderer())
        inside = shown.x0 <= box.x0 and box.x1 <= shown.x1 and shown.y0 <= box.y0 and box.y1 <= shown.y1
        assert inside, f"legend entry {text.get_text()!r} at {box.bounds} is cut off the PNG ({shown.bounds})"
    assert [ax.get_title() for ax in fig.axes] == [f"set{d}" for d in range(n_datasets)]
