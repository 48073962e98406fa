"""The built-in benchmark: deterministic, valid, and shaped so that looking well matters.

Version 2's properties are measured as the issue that asked for them put them, with one simple
classifier (ridge regression to one-hot labels on the mean of the views an episode saw), trained
on the training split's episodes of a policy and scored on the test split's
(lar_cli.data.synthetic.design_check; benchmarks/design_check.py prints the figures).
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import scipy.io

from lar_cli.core.errors import LarError
from lar_cli.data.projection import sun360_grid
from lar_cli.data.synthetic import (
    class_signatures,
    oracle_tours,
    synthetic_scenes,
    synthetic_turntable,
    write_synthetic_panoramas,
    write_synthetic_viewgrid,
)
from lar_cli.data.synthetic.design_check import (
    all_views,
    best_open_loop,
    elevation_row,
    load_bench,
    oracle,
    random_views,
    ridge,
)
from lar_cli.data.synthetic.panoramas import DISTRACTOR_BGR
from lar_cli.data.synthetic.v2 import DIRECTIONS_DEG, CueDesign, CueLayout
from lar_cli.data.viewgrid import open_viewgrid
from tests.conftest import run_cli

N_CLASSES = 10


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    path = tmp_path_factory.mktemp("syn") / "bench.h5"
    write_synthetic_viewgrid(path, instances=1300, classes=N_CLASSES, dim=64, seed=0, quiet=True)
    return load_bench(path)


@pytest.fixture(scope="module")
def bench_v1(tmp_path_factory):
    path = tmp_path_factory.mktemp("syn1") / "bench.h5"
    write_synthetic_viewgrid(path, instances=1300, classes=N_CLASSES, dim=64, seed=0, quiet=True, version=1)
    return load_bench(path)


# ------------------------------------------------------------------------------ what views tell


@pytest.mark.parametrize("version", [1, 2])
def test_every_view_together_identifies_the_class_but_one_random_view_does_not(bench, bench_v1, version):
    chosen = bench if version == 2 else bench_v1
    acc_all = all_views(chosen)
    acc_one = random_views(chosen, np.random.default_rng(0), 10)
    assert acc_all > 0.9
    assert acc_one < 0.5
    assert acc_all > acc_one + 0.4


def test_no_single_view_or_elevation_row_gives_the_class(bench, bench_v1):
    """Version 1 put every object on the horizon, so one sweep of that row was as good as every
    view; in version 2 no row is, and no single view comes near."""
    acc_all = all_views(bench)
    for row in range(12):
        row_cells = row * 12 + np.arange(12)
        one_view = bench.score(bench.fixed(row_cells[:, None]))  # each cell of the row, one at a time
        assert one_view < acc_all - 0.5, f"row {row}: one view {one_view:.2f}, all views {acc_all:.2f}"
        whole_row = elevation_row(bench, row)
        assert whole_row < acc_all - 0.1, f"row {row}: its 12 views {whole_row:.2f}, all views {acc_all:.2f}"
    horizon = bench_v1.meta.grid.elevations_deg.index(0.0)
    assert elevation_row(bench_v1, horizon) > all_views(bench_v1) - 0.05  # the shortcut this test is there to catch


def test_a_policy_that_reads_its_views_beats_every_fixed_sweep(bench):
    """The oracle follows what it sees (where the partners of a seen object are); the best
    open-loop policy is the best fixed move per step and start elevation, chosen on validation.
    Both are scored with the same classifier, on the same test episodes."""
    for steps in (3, 5):
        acc_oracle, acc_open_loop = oracle(bench, steps), best_open_loop(bench, steps)
        assert acc_oracle > acc_open_loop + 0.10, f"T={steps}: oracle {acc_oracle:.3f}, open loop {acc_open_loop:.3f}"


# ------------------------------------------------------------------------------ how scenes are made


def test_every_object_points_to_its_partner_and_is_shared_by_several_categories():
    design = CueDesign.draw(26, np.random.default_rng(0))
    assert len({tuple(sorted(c)) for c in design.classes.tolist()}) == 26  # kind sets all distinct
    usage = np.bincount(design.classes.ravel(), minlength=design.class_kinds)
    assert usage.min() >= 2  # no object gives the category away on its own
    assert np.bincount(design.direction_of(design.classes).ravel()).min() >= 2  # nor does a direction
    from lar_cli.data.synthetic.v2 import cue_layouts

    layout = cue_layouts(design, np.arange(26).repeat(20), np.random.default_rng(1))
    mine = layout.partner >= 0
    rows, cols = np.nonzero(mine)
    to = layout.partner[rows, cols]
    step = np.stack(
        [layout.lat_deg[rows, to] - layout.lat_deg[rows, cols], layout.lon_deg[rows, to] - layout.lon_deg[rows, cols]],
        1,
    )
    step[:, 1] = (step[:, 1] + 180) % 360 - 180
    expected = DIRECTIONS_DEG[design.direction_of(layout.kinds[rows, cols])]
    assert np.abs(step - expected).max() < 30  # the kind tells the way, up to the per-scene jitter
    assert (np.abs(layout.lat_deg) <= 60).all()
    assert np.isin(layout.kinds[~mine], np.arange(design.class_kinds, design.n_kinds)).all()


def test_the_oracle_goes_to_the_partner_of_what_it_saw():
    grid, motions = sun360_grid(), np.array([[e, a] for e in range(-2, 3) for a in range(-3, 4)])
    layout = CueLayout(
        labels=np.zeros(1, dtype=np.int64),
        kinds=np.array([[0, 3, 6]]),
        lon_deg=np.array([[0.0, 90.0, 60.0]]),
        lat_deg=np.array([[0.0, 0.0, 60.0]]),
        partner=np.array([[1, 2, 0]]),
    )
    horizon = grid.elevations_deg.index(0.0)
    tour = oracle_tours(layout, grid, motions, np.array([0]), np.array([horizon * 12]), 3)[0]
    assert [divmod(int(c), 12) for c in tour] == [(horizon, 0), (horizon, 3), (horizon + 2, 2)]


def test_a_files_scenes_are_redrawn_from_its_provenance(bench):
    design, layouts = synthetic_scenes(bench.meta)
    for split, labels in bench.labels.items():
        np.testing.assert_array_equal(layouts[split].labels, labels)
    assert design.classes.tolist() == bench.meta.extra["classes_kinds"]


def test_only_version_2_files_have_scenes_to_redraw(bench_v1):
    with pytest.raises(LarError, match="version 2"):
        synthetic_scenes(bench_v1.meta)


def test_one_object_is_shared_by_several_categories_in_version_1():
    sig = class_signatures(26, 14, np.random.default_rng(0))
    assert len({tuple(s) for s in sig}) == 26  # every category distinct
    usage = np.bincount(sig.ravel(), minlength=14)
    assert usage.min() >= 2  # no object gives the category away on its own


def test_same_seed_same_file_other_seed_other_file(tmp_path):
    paths = [tmp_path / f"{name}.h5" for name in ("a", "b", "c")]
    for path, seed in zip(paths, (5, 5, 6)):
        write_synthetic_viewgrid(path, instances=60, classes=4, dim=16, seed=seed, quiet=True)
    a, b, c = (open_viewgrid(p).load_split("train") for p in paths)
    np.testing.assert_array_equal(a.feats, b.feats)
    np.testing.assert_array_equal(a.labs, b.labs)
    assert not np.array_equal(a.feats, c.feats)


def test_grid_follows_the_paper():
    grid = sun360_grid()
    assert grid.shape == (12, 12)
    assert np.diff(grid.elevations_deg).tolist() == [30.0] * 11
    assert 0.0 in grid.elevations_deg and grid.wrap_elev and grid.wrap_azim


# ------------------------------------------------------------------------------ through the CLI


@pytest.mark.parametrize("version, dataset", [(None, "synthetic-sun360-v2"), (1, "synthetic-sun360")])
def test_cli_features_only_writes_a_valid_file_that_records_its_version(tmp_path, version, dataset):
    out = tmp_path / "f.h5"
    chosen = [] if version is None else ["--version", version]
    run_cli(
        "prepare",
        "synthetic",
        out,
        "--features-only",
        *chosen,
        "--instances",
        40,
        "--classes",
        4,
        "--grid",
        "4x6",
        "--dim",
        8,
        "--seed",
        3,
        "--quiet",
    )
    grid = open_viewgrid(out)
    assert grid.meta.grid.shape == (4, 6) and grid.meta.feature_dim == 8
    assert sum(grid.sizes.values()) == 40
    config = json.loads(grid.meta.provenance["config"])
    assert config["seed"] == 3 and config["version"] == (version or 2)
    assert grid.meta.dataset == dataset
    info = run_cli("info", out).output
    assert "4 elevations x 6 azimuths" in info


def test_cli_raw_mode_writes_panoramas_with_their_layouts_and_turntable(tmp_path):
    run_cli(
        "prepare",
        "synthetic",
        tmp_path,
        "--n-categories",
        3,
        "--per-category",
        2,
        "--pano-size",
        "128x64",
        "--objects",
        4,
        "--quiet",
    )
    jpgs = sorted((tmp_path / "panoramas").glob("*/*.jpg"))
    assert len(jpgs) == 6 and len({p.parent.name for p in jpgs}) == 3
    image = cv2.imread(str(jpgs[0]))
    assert image.shape == (64, 128, 3)
    recipe = json.loads((tmp_path / "panoramas" / "recipe.json").read_text())
    assert recipe["version"] == 2 and '"version": 2' in recipe["config"]
    assert sorted(recipe["layouts"]) == sorted(p.relative_to(tmp_path / "panoramas").as_posix() for p in jpgs)
    train = scipy.io.loadmat(tmp_path / "germs" / "train.mat")
    test = scipy.io.loadmat(tmp_path / "germs" / "test.mat")
    for mat in (train, test):
        n = mat["data"].shape[0]
        assert mat["joints"].shape == mat["labels"].shape == mat["track"].shape == (n, 1)
        assert mat["labels"].min() == 1 and mat["labels"].max() == 4  # 1-based, MATLAB style
    assert not set(train["track"].ravel()) & set(test["track"].ravel())


def _median_colours(root) -> tuple[np.ndarray, np.ndarray]:
    """Each panorama's median colour around the horizon (its wall) and its category index."""
    files = sorted(root.glob("*/*.jpg"))
    names = sorted({p.parent.name for p in files})
    walls = [cv2.imread(str(p)) for p in files]
    colours = np.stack([np.median(w[w.shape[0] * 3 // 8 : w.shape[0] * 5 // 8].reshape(-1, 3), axis=0) for w in walls])
    return colours, np.array([names.index(p.parent.name) for p in files])


def _leave_one_out_nearest_mean(x: np.ndarray, y: np.ndarray) -> float:
    right = 0
    for i in range(len(x)):
        keep = np.arange(len(x)) != i
        means = np.stack([x[keep & (y == c)].mean(0) for c in np.unique(y)])
        right += int(np.argmin(((means - x[i]) ** 2).sum(1)) == y[i])
    return right / len(x)


def test_no_colour_gives_the_category_in_version_2(tmp_path):
    """Version 1 painted every category's walls its own colour; version 2's walls are random
    greys, and each object's colour (its kind) is shared by several categories."""
    accuracy = {}
    for version in (1, 2):
        root = write_synthetic_panoramas(
            tmp_path / f"v{version}", categories=10, per_category=5, pano_size=(64, 32), quiet=True, version=version
        )
        accuracy[version] = _leave_one_out_nearest_mean(*_median_colours(root))
    chance = 1 / 10
    assert accuracy[2] < chance + 0.15, accuracy
    assert accuracy[1] > accuracy[2] + 0.3, accuracy  # the cue this test is there to catch
    recipe = json.loads((tmp_path / "v2" / "panoramas" / "recipe.json").read_text())
    assert np.bincount(np.ravel(recipe["classes_kinds"])).min() >= 2  # a kind's colour: several categories


def test_panoramas_draw_every_object_where_the_recipe_says_in_its_own_colour(tmp_path):
    from lar_cli.data.synthetic.panoramas import Version2Panoramas

    root = write_synthetic_panoramas(tmp_path, categories=4, per_category=3, pano_size=(256, 128), seed=0, quiet=True)
    recipe = json.loads((root / "recipe.json").read_text())
    palette = Version2Panoramas(4, 3, seed=0).colours  # one per kind
    assert len(np.unique(palette[: -len(DISTRACTOR_BGR)], axis=0)) == len(palette) - len(DISTRACTOR_BGR)
    drawn = []
    for name, layout in recipe["layouts"].items():
        image = cv2.imread(str(root / name)).astype(np.float32)
        for kind, lon, lat in zip(layout["kinds"], layout["lon_deg"], layout["lat_deg"]):
            row, col = int((90 - lat) / 180 * 128), int((lon + 180) / 360 * 256) % 256
            window = image[max(row - 12, 0) : row + 13, np.arange(col - 12, col + 13) % 256].reshape(-1, 3)
            drawn.append((np.abs(window - palette[kind]).max(1) < 30).sum() > 5)
    assert np.mean(drawn) > 0.9  # all but the few objects another one covers


def test_no_shape_reaches_past_the_square_the_renderer_shades():
    """The renderer shades an object only within COVERED_MIN_DEPTH of its centre, the
    circle round the square |u|, |v| <= 1: a shape that reached further would be cut off."""
    from lar_cli.data.synthetic.panoramas import COVERED_MIN_DEPTH, N_SHAPES, OBJECT_HALF_SIZE_DEG, _shape_mask

    u, v = np.meshgrid(np.linspace(-3, 3, 601), np.linspace(-3, 3, 601))
    outside = np.maximum(np.abs(u), np.abs(v)) > 1.0
    for shape in range(N_SHAPES):
        covered = _shape_mask(shape, u, v)
        assert covered.any() and not (covered & outside).any(), shape
    corner = np.tan(np.radians(OBJECT_HALF_SIZE_DEG)) * np.sqrt(2.0)  # the square's corner, on the tangent plane
    assert np.cos(np.arctan(corner)) == pytest.approx(COVERED_MIN_DEPTH)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--features-only", "--grid", "12"], "--grid"),
        (["--pano-size", "300x300"], "2:1"),
        (["--features-only", "--instances", "5", "--classes", "26"], "too few"),
        (["--features-only", "--version", "3"], "--version"),
    ],
)
def test_bad_arguments_are_one_line_errors(tmp_path, args, message):
    out = tmp_path / ("x.h5" if "--features-only" in args else "raw")
    result = run_cli("prepare", "synthetic", out, *args, expect=2)
    assert message in result.output and "Traceback" not in result.output


# ------------------------------------------------------------------------------ the turntable


def test_in_version_2_a_turntable_view_tells_which_way_to_turn():
    """Away from its facet an object shows which side the facet is on; version 1's did not."""
    accuracy = {}
    for version in (1, 2):
        frames = synthetic_turntable(objects=12, seed=0, version=version)
        facet = _facet_angles(frames["train"])
        side = {s: (facet[f["labels"][:, 0] - 1] > f["joints"][:, 0]).astype(int) for s, f in frames.items()}
        weights = ridge(frames["train"]["data"], side["train"])
        test = frames["test"]["data"]
        accuracy[version] = float(((np.c_[test, np.ones(len(test))] @ weights).argmax(1) == side["test"]).mean())
    assert accuracy[2] > 0.8 and accuracy[2] > accuracy[1] + 0.1, accuracy


def _facet_angles(frames: dict[str, np.ndarray]) -> np.ndarray:
    """Each object's facet angle as its frames show it: where they stand out most from its mean look."""
    obj, angle, x = frames["labels"][:, 0] - 1, frames["joints"][:, 0], frames["data"]
    found = []
    for o in range(obj.max() + 1):
        mine = obj == o
        found.append(angle[mine][np.argmax(np.linalg.norm(x[mine] - x[mine].mean(0), axis=1))])
    return np.asarray(found)


def test_turntable_prepares_into_a_grid_where_some_angles_are_missing(tmp_path):
    """Synthetic turntable -> `lar prepare germs` end to end; its facets reward looking around."""
    run_cli(
        "prepare",
        "synthetic",
        tmp_path,
        "--n-categories",
        2,
        "--per-category",
        1,
        "--pano-size",
        "64x32",
        "--objects",
        12,
        "--quiet",
    )
    out = tmp_path / "germs.h5"
    run_cli("prepare", "germs", tmp_path / "germs", out, "--bins", 12, "--quiet")
    grid = open_viewgrid(out)
    assert grid.meta.grid.shape == (1, 12) and len(grid.meta.classes) == 12
    assert grid.sizes["test"] == 12 * 3  # 3 test videos per object
    assert grid.meta.proprio_axis == "azimuth"
    train, test = grid.load_split("train"), grid.load_split("test")
    assert train.valid is not None and not train.valid.all() and train.valid.mean() > 0.5

    def acc(w, x, y):
        return float(((np.c_[x, np.ones(len(x))] @ w).argmax(1) == y).mean())

    def masked_mean(split):
        v = split.valid[:, 0, :, None]
        return (split.feats[:, 0].astype(np.float32) * v).sum(1) / v.sum(1)

    def one_valid_view(split, rng):
        idx = [rng.choice(np.flatnonzero(row)) for row in split.valid[:, 0]]
        return split.feats[np.arange(len(split)), 0, idx].astype(np.float32)

    rng = np.random.default_rng(0)
    acc_all = acc(ridge(masked_mean(train), train.labs), masked_mean(test), test.labs)
    single = ridge(np.concatenate([one_valid_view(train, rng) for _ in range(10)]), np.tile(train.labs, 10))
    acc_one = acc(single, one_valid_view(test, rng), test.labs)
    assert acc_all > acc_one + 0.15


def test_a_failed_jpeg_encode_is_an_error_and_leaves_no_file(tmp_path, monkeypatch):
    monkeypatch.setattr(cv2, "imencode", lambda *args: (False, np.zeros(0, np.uint8)))
    with pytest.raises(LarError, match="could not encode"):
        write_synthetic_panoramas(tmp_path, categories=2, per_category=1, pano_size=(64, 32), quiet=True)
    assert not [p for p in tmp_path.rglob("*") if p.is_file()]


# ----------------------------------------------------------- an output that is there (issue 23)

SMALL_FEATURES = ("--features-only", "--instances", 40, "--classes", 4, "--grid", "4x6", "--dim", 8, "--quiet")


def test_features_only_again_is_already_done_and_other_settings_are_refused(tmp_path):
    out = tmp_path / "f.h5"
    run_cli("prepare", "synthetic", out, *SMALL_FEATURES)
    before = (out.read_bytes(), out.stat().st_mtime_ns)
    again = run_cli("prepare", "synthetic", out, *SMALL_FEATURES).output
    assert again.strip() == (
        f"{out}: already done (train 28, val 4, test 8; same settings and inputs), nothing rewritten;"
        " --overwrite rebuilds it"
    )
    other = run_cli("prepare", "synthetic", out, *SMALL_FEATURES, "--seed", 1, expect=2).output.strip()
    assert other == (
        f"Error: {out}: exists, made with other settings or inputs (seed); "
        "pass --overwrite to replace it, or choose another output"
    )
    assert (out.read_bytes(), out.stat().st_mtime_ns) == before
    run_cli("prepare", "synthetic", out, *SMALL_FEATURES, "--seed", 1, "--overwrite")
    assert json.loads(open_viewgrid(out).meta.provenance["config"])["seed"] == 1


def test_features_only_too_few_instances_to_train_on_are_refused(tmp_path):
    result = run_cli(
        "prepare", "synthetic", tmp_path / "f.h5", "--features-only", "--instances", 8, "--classes", 2, expect=2
    )
    assert result.output.strip() == (
        "Error: --instances: the split would hold train 5, val 1, test 2 instances, but lar train needs at least"
        " 2 train and 2 val and evaluation 1 test; use --instances 15 or more"
    )


def test_features_only_on_a_full_disk_is_refused_before_any_work(tmp_path, monkeypatch):
    import shutil

    real = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage", lambda p: real(p)._replace(free=1_000_000))
    result = run_cli("prepare", "synthetic", tmp_path / "f.h5", "--features-only", "--instances", 2000, expect=2)
    assert result.output.strip() == (
        f"Error: {tmp_path}: 1.0 MB free, but writing f.h5 needs about 589.8 MB; free some space or write elsewhere"
    )
    assert list(tmp_path.iterdir()) == []


def test_raw_mode_refuses_an_earlier_benchmark_unless_overwrite_which_replaces_it_whole(tmp_path):
    def raw(categories: int, *extra):
        return run_cli(
            "prepare", "synthetic", tmp_path, "--n-categories", categories, "--per-category", 1, "--pano-size",
            "64x32", "--objects", 2, "--quiet", *extra, expect=None,
        )  # fmt: skip

    assert raw(3).exit_code == 0
    refused = raw(2)
    assert (refused.exit_code, refused.output.strip()) == (
        2,
        f"Error: {tmp_path}: already holds panoramas/, germs/; --overwrite replaces them",
    )
    assert raw(2, "--overwrite").exit_code == 0
    assert len([p for p in (tmp_path / "panoramas").iterdir() if p.is_dir()]) == 2  # not 2 of 3 mixed in
