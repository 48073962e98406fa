"""``lar prepare sun360`` and ``lar prepare merge``: the file they write, the split and its
manifest, bad inputs, kill-and-resume and shards, end to end and unit by unit."""

from __future__ import annotations

import csv
import json
import shutil
import signal
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from lar_cli.core.errors import LarError
from lar_cli.data.features import HogExtractor
from lar_cli.data.motions import block_motions
from lar_cli.data.projection import project_views, sun360_grid
from lar_cli.data.sun360 import (
    Entry,
    PanoramaError,
    Sun360Config,
    assign_splits,
    load_panorama,
    parse_categories,
    prepare_sun360,
    scan_panoramas,
)
from lar_cli.data.viewgrid import SPLITS, open_viewgrid
from tests.conftest import (
    needs_proc,
    run_cli,
    signal_main_process_when,
)

FAST = ("--backbone", "hog", "--view-size", "16", "--thumbnails", "8", "--quiet")
N_PER_CLASS = 24


def _pano(seed: int, h: int = 32) -> np.ndarray:
    """A smooth random colour field, different for every seed (BGR uint8, 2:1)."""
    coarse = np.random.default_rng(seed).integers(0, 256, size=(4, 8, 3)).astype(np.uint8)
    return cv2.resize(coarse, (2 * h, h), interpolation=cv2.INTER_CUBIC)


@pytest.fixture(scope="module")
def pano_root(tmp_path_factory) -> Path:
    """Two categories of good panoramas plus one of every kind of bad input."""
    root = tmp_path_factory.mktemp("panos")
    for c, name in enumerate(("beach", "forest")):
        (root / name).mkdir()
        for i in range(N_PER_CLASS):
            cv2.imwrite(str(root / name / f"p{i:02d}.jpg"), _pano(100 * c + i))
    odd = root / "forest"
    (odd / "corrupt.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    (odd / "empty.jpg").write_bytes(b"")
    cv2.imwrite(str(odd / "square.png"), np.zeros((32, 32, 3), np.uint8))
    cv2.imwrite(str(odd / "grey.png"), cv2.cvtColor(_pano(7), cv2.COLOR_BGR2GRAY))
    cv2.imwrite(str(odd / "deep16.png"), _pano(8).astype(np.uint16) * 257)
    cv2.imwrite(str(odd / "deep8.png"), _pano(8))
    shutil.copy(root / "beach" / "p00.jpg", root / "beach" / "zz_copy.jpg")
    (root / "void").mkdir()
    (root / "notes.txt").write_text("not a category")
    return root


@pytest.fixture(scope="module")
def reference(pano_root, tmp_path_factory) -> Path:
    """One uninterrupted run that resumed and sharded runs must reproduce."""
    out = tmp_path_factory.mktemp("ref") / "ref.h5"
    run_cli("prepare", "sun360", pano_root, out, *FAST, "--workers", "0")
    return out


def _contents(path: Path, scan_problems: bool = True) -> dict:
    """Everything that must agree between two runs of one job (provenance may differ)."""
    grid = open_viewgrid(path)
    extra = {k: v for k, v in grid.meta.extra.items() if k != "shard"}
    if not scan_problems:  # a run from a manifest never sees files or folders the manifest left out
        extra["skipped"] = {
            p: r for p, r in extra["skipped"].items() if not (r.startswith(("duplicate", "empty")) or p.endswith("/"))
        }
    out = {"classes": grid.meta.classes, "extra": extra, "sizes": grid.sizes}
    with h5py.File(path, "r") as handle:
        for key in (
            "grid_shape",
            "elevations_deg",
            "azimuths_deg",
            "wrap",
            "motions",
            "backbone",
            "feature_dim",
            "fov_deg",
            "view_size",
            "default_T",
            "proprio_axis",
        ):
            out[key] = np.asarray(handle.attrs[key]).tolist()
        for split in SPLITS:
            for key in ("feats", "labs", "ids", "views"):
                out[f"{split}/{key}"] = handle[f"{split}/{key}"][()]
    return out


def _assert_same(a: Path, b: Path, scan_problems: bool = True) -> None:
    ca, cb = _contents(a, scan_problems), _contents(b, scan_problems)
    assert ca.keys() == cb.keys()
    for key in ca:
        if isinstance(ca[key], np.ndarray):
            np.testing.assert_array_equal(ca[key], cb[key], err_msg=key)
        else:
            assert ca[key] == cb[key], key


# ------------------------------------------------------------------------------ end to end


def test_file_holds_the_paper_setting_and_the_right_views(pano_root, reference):
    grid = open_viewgrid(reference)
    meta = grid.meta
    assert meta.dataset == "sun360" and meta.proprio_axis == "elevation" and meta.default_T == 5
    assert meta.grid == sun360_grid() and meta.grid.wrap_elev and meta.grid.wrap_azim
    assert meta.motions.shape == (35, 2) and [0, 0] in meta.motions.tolist()
    assert meta.motions.min(0).tolist() == [-2, -3] and meta.motions.max(0).tolist() == [2, 3]
    assert meta.classes == ["beach", "forest"]
    assert (meta.fov_deg, meta.view_size, meta.backbone) == (45.0, (16, 16), "hog")
    assert meta.feature_dim == HogExtractor().dim
    assert json.loads(meta.provenance["config"])["backbone"] == "hog"
    # An instance's features and thumbnails are those of its own panorama's views.
    test = grid.load_split("test", with_views=True)
    k = next(i for i, x in enumerate(test.ids) if x.endswith(".jpg"))
    rgb = cv2.cvtColor(cv2.imread(str(pano_root / test.ids[k])), cv2.COLOR_BGR2RGB)
    views = project_views(rgb, meta.grid, 45.0, (16, 16)).reshape(-1, 16, 16, 3)
    expected = HogExtractor()(views).reshape(12, 12, -1).astype(np.float16)
    np.testing.assert_array_equal(test.feats[k], expected)
    thumbs = np.stack([cv2.resize(v, (8, 8), interpolation=cv2.INTER_AREA) for v in views])
    np.testing.assert_array_equal(test.views[k], thumbs.reshape(12, 12, 8, 8, 3))
    assert test.labs[k] == meta.classes.index(test.ids[k].split("/")[0])


def test_bad_inputs_are_listed_and_the_job_goes_on(pano_root, reference):
    grid = open_viewgrid(reference)
    skipped = grid.meta.extra["skipped"]
    assert "cannot be decoded" in skipped["forest/corrupt.jpg"]
    assert skipped["forest/empty.jpg"] == "empty file"
    assert "32x32 is not a 2:1" in skipped["forest/square.png"]
    assert skipped["beach/zz_copy.jpg"] == "duplicate of beach/p00.jpg"
    assert "empty category" in skipped["void/"]
    assert len(skipped) == 5
    ids = {i: (s, k) for s in SPLITS for k, i in enumerate(grid.load_split(s).ids)}
    assert "forest/grey.png" in ids and sum(grid.sizes.values()) == 2 * N_PER_CLASS + 3
    # 16-bit input is scaled to the same 8-bit image, so it gives the same features.
    feats = {
        name: grid.load_split(ids[name][0]).feats[ids[name][1]] for name in ("forest/deep16.png", "forest/deep8.png")
    }
    np.testing.assert_array_equal(feats["forest/deep16.png"], feats["forest/deep8.png"])


def test_summary_names_the_files_left_out(pano_root, tmp_path):
    result = run_cli("prepare", "sun360", pano_root, tmp_path / "o.h5", *FAST, "--workers", "1")
    assert "left out 1 category folder(s):\n  void/: empty category folder" in result.output
    assert "left out 4 file(s)" in result.output
    assert "forest/corrupt.jpg: cannot be decoded" in result.output
    assert "Traceback" not in result.output


def test_split_is_stratified_seeded_and_reproduced_by_the_manifest(pano_root, reference, tmp_path):
    manifest = reference.with_name("ref.manifest.csv")
    with open(manifest, newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert rows[0].keys() == {"path", "category", "split", "sha256"}
    for category in ("beach", "forest"):
        splits = [r["split"] for r in rows if r["category"] == category]
        n_test = round(len(splits) * 0.2)
        assert splits.count("test") == n_test
        assert splits.count("val") == round((len(splits) - n_test) * 0.1)
    other = tmp_path / "seed1.h5"
    run_cli("prepare", "sun360", pano_root, other, *FAST, "--workers", "0", "--seed", "1")
    test_ids = open_viewgrid(reference).load_split("test").ids
    assert open_viewgrid(other).load_split("test").ids != test_ids
    again = tmp_path / "again.h5"
    run_cli("prepare", "sun360", pano_root, again, *FAST, "--workers", "0", "--seed", "1", "--manifest", manifest)
    _assert_same(again, reference, scan_problems=False)


def test_manifest_rows_are_checked(pano_root, reference, tmp_path):
    lines = reference.with_name("ref.manifest.csv").read_text().splitlines()
    twice = tmp_path / "twice.csv"
    twice.write_text("\n".join(lines + [lines[1]]) + "\n")
    result = run_cli("prepare", "sun360", pano_root, tmp_path / "o.h5", *FAST, "--manifest", twice, expect=2)
    first = lines[1].split(",")
    assert f"twice.csv: line {len(lines) + 1}: {first[0]} is listed twice" in result.output
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join([lines[0], ",".join(first[:2] + ["holdout"] + first[3:])]) + "\n")
    result = run_cli("prepare", "sun360", pano_root, tmp_path / "o.h5", *FAST, "--manifest", bad, expect=2)
    assert "bad.csv: line 2: split 'holdout'" in result.output


def test_changed_file_breaks_a_manifest(pano_root, reference, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(pano_root, root)
    cv2.imwrite(str(root / "beach" / "p01.jpg"), _pano(999))
    manifest = reference.with_name("ref.manifest.csv")
    result = run_cli("prepare", "sun360", root, tmp_path / "x.h5", *FAST, "--manifest", manifest, expect=2)
    assert "p01.jpg: changed since" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "x.h5").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (("--grid", "12by12"), "--grid must look like 12x12"),
        (("--shard", "3/2"), "K must be between 1 and N"),
        (("--backbone", "nonet"), "unknown backbone 'nonet'"),
        (("--split", "1.5"), "--split must be in (0, 1]"),
        (("--view-size", "0"), "--view-size must be at least 8"),
        (("--fov", "180"), "--fov must be between 0 and 180"),
        (("--grid", "0x12"), "--grid sizes must be positive"),
        (("--min-per-category", "-1"), "--min-per-category must be 0 or more"),
        (("--categories", " , "), "--categories names no category"),
        (("--categories", "lists/paper26.txt"), "'lists/paper26.txt' is neither a file nor a category"),
    ],
)
def test_bad_options_are_one_line_errors(pano_root, tmp_path, args, message):
    result = run_cli("prepare", "sun360", pano_root, tmp_path / "o.h5", *FAST, *args, expect=2)
    assert message in result.output and "Traceback" not in result.output


def test_folder_without_panoramas(tmp_path):
    (tmp_path / "cat").mkdir()
    result = run_cli("prepare", "sun360", tmp_path, tmp_path / "o.h5", *FAST, expect=2)
    assert f"{tmp_path}: no panoramas found" in result.output
    result = run_cli("prepare", "sun360", tmp_path / "nope", tmp_path / "o.h5", *FAST, expect=2)
    assert "nope: no such folder" in result.output


def test_googlenet_with_random_weights_is_recorded(pano_root, tmp_path):
    root = tmp_path / "two"
    (root / "a").mkdir(parents=True)
    for i in range(2):
        shutil.copy(pano_root / "beach" / f"p0{i}.jpg", root / "a")
    out = tmp_path / "g.h5"
    run_cli(
        "prepare",
        "sun360",
        root,
        out,
        "--weights",
        "random",
        "--view-size",
        "32",
        "--grid",
        "2x3",
        "--quiet",
        "--workers",
        "0",
    )
    meta = open_viewgrid(out).meta
    assert (meta.backbone, meta.feature_dim, meta.grid.shape) == ("googlenet", 1024, (2, 3))
    assert meta.extra["weights"] == "random (seed 0)" and meta.weights_sha256 == ""
    feats = open_viewgrid(out).load_split("train").feats
    assert np.isfinite(feats).all() and np.abs(feats).mean() > 1e-3


def test_missing_googlenet_weights_offline_fail_before_any_work(pano_root, tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    result = run_cli("prepare", "sun360", pano_root, tmp_path / "o.h5", "--offline", "--quiet", expect=2)
    assert "googlenet-1378be20.pth" in result.output and "offline" in result.output
    assert not (tmp_path / "o.h5.parts").exists() and not (tmp_path / "o.manifest.csv").exists()


# ------------------------------------------------------- nested trees, choosing categories

NESTED = {  # SUN360's own layout (pano1024x512/indoor/..., .../outdoor/...), real panoramas
    "indoor/room": ("interior", "studio"),
    "outdoor/city": ("city", "courtyard"),
    "outdoor/nature/forest": ("forest",),
    "outdoor/sky": ("night", "sunrise", "sunset"),
}
SMALL = ("--backbone", "pixels", "--view-size", "16", "--grid", "2x3", "--thumbnails", "4", "--workers", "0")


@pytest.fixture
def nested_root(tmp_path, fixture_panoramas) -> Path:
    """The eight fixture panoramas in four categories at three depths, plus an empty leaf."""
    root = tmp_path / "pano1024x512"
    for folder, names in NESTED.items():
        (root / folder).mkdir(parents=True)
        for name in names:
            shutil.copy(fixture_panoramas / f"{name}.jpg", root / folder)
    (root / "indoor" / "attic").mkdir()
    return root


def _manifest_rows(out: Path) -> list[dict[str, str]]:
    with open(out.with_name(out.stem + ".manifest.csv"), newline="") as handle:
        return list(csv.DictReader(handle))


def test_nested_tree_categories_are_the_folders_holding_images(nested_root, tmp_path):
    out = tmp_path / "nested.h5"
    result = run_cli("prepare", "sun360", nested_root, out, *SMALL)
    rows = _manifest_rows(out)
    expected = [f"{folder}/{name}.jpg" for folder in sorted(NESTED) for name in NESTED[folder]]
    assert [r["path"] for r in rows] == expected  # sorted by folder path, then file name
    assert [r["category"] for r in rows] == [p.split("/")[-2] for p in expected]  # the leaf name
    grid = open_viewgrid(out)
    assert grid.meta.classes == ["city", "forest", "room", "sky"]
    for split in SPLITS:
        data = grid.load_split(split)
        assert [grid.meta.classes[k] for k in data.labs] == [i.split("/")[-2] for i in data.ids]
    assert sum(grid.sizes.values()) == 8
    # Folders that only group categories (indoor/, outdoor/nature/) are not empty categories.
    assert grid.meta.extra["skipped"] == {"indoor/attic/": "empty category folder (no .jpg/.png files)"}
    assert "left out 1 category folder(s):\n  indoor/attic/: empty category folder" in result.output


def test_categories_choose_a_subset_by_list_or_file(nested_root, tmp_path):
    listed = tmp_path / "listed.h5"
    result = run_cli("prepare", "sun360", nested_root, listed, *SMALL, "--categories", "sky,city")
    assert open_viewgrid(listed).meta.classes == ["city", "sky"]
    assert {r["category"] for r in _manifest_rows(listed)} == {"city", "sky"}
    assert "indoor/room/: category not selected" in result.output
    assert "outdoor/nature/forest/: category not selected" in result.output
    subset = tmp_path / "subset.txt"
    subset.write_text("# the paper used a subset\n\ncity   # outdoor\n  sky\n")
    from_file = tmp_path / "from_file.h5"
    run_cli("prepare", "sun360", nested_root, from_file, *SMALL, "--categories", subset, "--quiet")
    assert _manifest_rows(from_file) == _manifest_rows(listed)
    _assert_same(from_file, listed)
    config = json.loads(open_viewgrid(from_file).meta.provenance["config"])
    assert config["categories"] == ["city", "sky"]


def test_a_category_that_is_not_there_is_a_one_line_error(nested_root, tmp_path):
    result = run_cli(
        "prepare", "sun360", nested_root, tmp_path / "o.h5", *SMALL, "--categories", "city,bedroom", expect=2
    )
    message = result.output.strip()
    assert "\n" not in message and "Traceback" not in message
    assert "no folder named bedroom holds panoramas; found: city, forest, room, sky" in message
    assert not (tmp_path / "o.h5").exists() and not (tmp_path / "o.manifest.csv").exists()


def test_min_per_category_leaves_small_categories_out(nested_root, tmp_path):
    out = tmp_path / "min.h5"
    result = run_cli("prepare", "sun360", nested_root, out, *SMALL, "--min-per-category", "2")
    grid = open_viewgrid(out)
    assert grid.meta.classes == ["city", "room", "sky"] and sum(grid.sizes.values()) == 7
    reason = "fewer than 2 panoramas (has 1; --min-per-category)"
    assert grid.meta.extra["skipped"]["outdoor/nature/forest/"] == reason
    assert f"outdoor/nature/forest/: {reason}" in result.output
    both = run_cli(
        "prepare",
        "sun360",
        nested_root,
        tmp_path / "both.h5",
        *SMALL,
        "--categories",
        "forest,sky,room",
        "--min-per-category",
        "3",
    ).output
    assert open_viewgrid(tmp_path / "both.h5").meta.classes == ["sky"]
    assert "outdoor/city/: category not selected" in both
    assert "indoor/room/: fewer than 3 panoramas (has 2" in both
    result = run_cli(
        "prepare", "sun360", nested_root, tmp_path / "none.h5", *SMALL, "--min-per-category", "4", expect=2
    )
    assert "no category has 4 or more panoramas (the most is 3" in result.output


def test_one_name_in_two_places_is_refused_unless_left_out(nested_root, tmp_path):
    (nested_root / "indoor" / "city").mkdir()
    shutil.copy(nested_root / "indoor" / "room" / "studio.jpg", nested_root / "indoor" / "city" / "mall.jpg")
    result = run_cli("prepare", "sun360", nested_root, tmp_path / "o.h5", *SMALL, expect=2)
    assert "category 'city' is both indoor/city/ and outdoor/city/" in result.output
    assert "Traceback" not in result.output
    run_cli("prepare", "sun360", nested_root, tmp_path / "o.h5", *SMALL, "--categories", "room,sky")
    assert open_viewgrid(tmp_path / "o.h5").meta.classes == ["room", "sky"]


def test_a_manifest_refuses_category_options(nested_root, tmp_path):
    out = tmp_path / "o.h5"
    run_cli("prepare", "sun360", nested_root, out, *SMALL, "--quiet")
    manifest = out.with_name("o.manifest.csv")
    for option in (("--categories", "city"), ("--min-per-category", "2")):
        result = run_cli(
            "prepare", "sun360", nested_root, tmp_path / "m.h5", *SMALL, "--manifest", manifest, *option, expect=2
        )
        assert "a --manifest has already chosen them" in result.output
    # The manifest of a subset run is the way to reproduce that subset.
    subset = tmp_path / "subset.h5"
    run_cli("prepare", "sun360", nested_root, subset, *SMALL, "--categories", "room", "--quiet")
    again = tmp_path / "again.h5"
    run_cli(
        "prepare",
        "sun360",
        nested_root,
        again,
        *SMALL,
        "--quiet",
        "--manifest",
        subset.with_name("subset.manifest.csv"),
    )
    _assert_same(again, subset, scan_problems=False)


# ------------------------------------------------------------------- resume, shards, merge


def _interrupt_mid_run(pano_root: Path, out: Path, sig: int):
    """Start the job as a real process with two workers and send ``sig`` to its main process
    alone (as a job manager might) once a few panoramas are done; the workers and the rest of
    the process tree must end with it."""
    parts = out.with_name(out.name + ".parts")
    args = ["prepare", "sun360", pano_root, out, *FAST, "--workers", "2"]
    tree, returncode, stderr = signal_main_process_when(
        args, lambda: len(list(parts.glob("*.npz"))) >= 5, "five finished panoramas", sig
    )
    assert len(tree) >= 2, "the two workers were running"
    done = len(list(parts.glob("*.npz")))
    assert 5 <= done < 2 * N_PER_CLASS and not out.exists(), "the interruption must land mid-run"
    return returncode, stderr


@needs_proc
def test_killed_job_resumes_to_the_same_file(pano_root, reference, tmp_path):
    out = tmp_path / "killed.h5"
    code, _ = _interrupt_mid_run(pano_root, out, signal.SIGKILL)  # its workers die with it
    assert code == -signal.SIGKILL
    # What a kill can leave: a half-written part and a half-written final file.
    (tmp_path / "killed.h5.parts" / "0000000.tmp.npz").write_bytes(b"half")
    stale = tmp_path / ".killed.h5.tmp-99999"
    stale.write_bytes(b"half")
    result = run_cli("prepare", "sun360", pano_root, out, *FAST, "--workers", "1")
    assert "already done" in result.output
    assert not (tmp_path / "killed.h5.parts").exists() and not stale.exists()
    _assert_same(out, reference)


@needs_proc
@pytest.mark.parametrize(
    "sig, code, message",
    [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated (SIGTERM)")],
    ids=["ctrl-c", "sigterm"],
)
def test_ctrl_c_or_sigterm_stops_cleanly_and_resumes(pano_root, reference, tmp_path, sig, code, message):
    out = tmp_path / "int.h5"
    returncode, stderr = _interrupt_mid_run(pano_root, out, sig)
    assert returncode == code and stderr.strip() == (
        f"Error: {message}; finished work is kept, rerun the same command to resume"
    )
    run_cli("prepare", "sun360", pano_root, out, *FAST, "--workers", "0")
    _assert_same(out, reference)


def test_resume_refuses_other_options(pano_root, tmp_path):
    out = tmp_path / "o.h5"
    parts = tmp_path / "o.h5.parts"
    parts.mkdir()
    (parts / "job.json").write_text(json.dumps({"config": {"view_size": 99}}))
    result = run_cli("prepare", "sun360", pano_root, out, *FAST, expect=2)
    assert "o.h5.parts: holds an unfinished job with other options" in result.output


def test_shards_merge_into_the_single_run_file(pano_root, reference, tmp_path):
    shards = [tmp_path / f"s{k}.h5" for k in (1, 2, 3)]
    for k, path in enumerate(shards, start=1):
        run_cli("prepare", "sun360", pano_root, path, *FAST, "--workers", "0", "--shard", f"{k}/3")
    n_shard = sum(open_viewgrid(shards[0]).sizes.values())
    assert 0 < n_shard < sum(open_viewgrid(reference).sizes.values())
    merged = tmp_path / "merged.h5"
    run_cli("prepare", "merge", shards[2], shards[0], shards[1], merged)
    _assert_same(merged, reference)
    result = run_cli("prepare", "merge", shards[0], shards[1], tmp_path / "m2.h5", expect=2)
    assert "missing 3" in result.output
    result = run_cli("prepare", "merge", reference, shards[1], tmp_path / "m3.h5", expect=2)
    assert "ref.h5: not a shard" in result.output


# --------------------------------------------------------------------------------- units


def test_scan_lists_duplicates_and_empty_folders(pano_root):
    inventory = scan_panoramas(pano_root)
    paths = [e.path for e in inventory.entries]
    assert paths == sorted(paths) and "beach/zz_copy.jpg" not in paths
    assert "notes.txt" not in paths
    assert {e.category for e in inventory.entries} == {"beach", "forest"}


def test_small_categories_do_not_take_their_duplicates_along(tmp_path):
    """A kept file that copies a file of a category left out is a panorama again, not a
    'duplicate' of something the dataset no longer holds."""
    for folder in ("a_small", "b_big"):
        (tmp_path / folder).mkdir()
    cv2.imwrite(str(tmp_path / "a_small" / "only.jpg"), _pano(1))
    shutil.copy(tmp_path / "a_small" / "only.jpg", tmp_path / "b_big" / "copy.jpg")
    for i in range(2):
        cv2.imwrite(str(tmp_path / "b_big" / f"p{i}.jpg"), _pano(10 + i))
    assert "b_big/copy.jpg" in scan_panoramas(tmp_path).skipped
    inventory = scan_panoramas(tmp_path, min_per_category=2)
    assert [e.path for e in inventory.entries] == ["b_big/copy.jpg", "b_big/p0.jpg", "b_big/p1.jpg"]
    assert list(inventory.skipped) == ["a_small/"]


def test_linked_category_folders_are_followed_once(tmp_path):
    store = tmp_path / "store" / "beach"
    store.mkdir(parents=True)
    cv2.imwrite(str(store / "p.jpg"), _pano(3))
    root = tmp_path / "subset"
    root.mkdir()
    (root / "beach").symlink_to(store)
    (root / "beach_again").symlink_to(store)  # the same real folder: scanned once
    (store / "loop").symlink_to(root)  # a link loop must not recurse forever
    assert [e.path for e in scan_panoramas(root).entries] == ["beach/p.jpg"]


def test_category_lists_and_options_pin_the_job(tmp_path):
    listing = tmp_path / "list.txt"
    listing.write_text("b\n# a comment\n\na\n")
    assert parse_categories(str(listing)) == ("b", "a")
    assert parse_categories("b, a,") == ("b", "a")
    key = Sun360Config(categories=("b", "a", "b")).job_key()
    assert key["categories"] == ("a", "b") == Sun360Config(categories=["a", "b"]).categories
    assert key != Sun360Config(categories=("a",)).job_key()
    assert Sun360Config(min_per_category=5).job_key()["min_per_category"] == 5
    listing.write_text("# nothing\n")
    with pytest.raises(LarError, match="list.txt: lists no category names"):
        parse_categories(str(listing))
    with pytest.raises(LarError, match="sequence of names"):
        Sun360Config(categories="beach")


def test_assign_splits_is_seeded_and_keeps_row_order():
    entries = [Entry(f"c{i % 3}/{i}.jpg", f"c{i % 3}", "", str(i)) for i in range(60)]
    a = assign_splits(entries, 0.8, 0.25, seed=5)
    assert [e.path for e in a] == [e.path for e in entries]
    assert a == assign_splits(entries, 0.8, 0.25, seed=5)
    assert a != assign_splits(entries, 0.8, 0.25, seed=6)
    for c in ("c0", "c1", "c2"):
        splits = [e.split for e in a if e.category == c]
        assert (splits.count("train"), splits.count("val"), splits.count("test")) == (12, 4, 4)


def test_load_panorama_normalises_pixel_formats(tmp_path):
    grey = tmp_path / "g.png"
    cv2.imwrite(str(grey), np.full((8, 16), 77, np.uint8))
    assert load_panorama(grey).shape == (8, 16, 3) and (load_panorama(grey) == 77).all()
    rgba = tmp_path / "a.png"
    bgra = np.dstack([np.full((8, 16, 3), (10, 20, 30), np.uint8), np.zeros((8, 16), np.uint8)])
    cv2.imwrite(str(rgba), bgra)
    assert load_panorama(rgba)[0, 0].tolist() == [30, 20, 10]  # RGB order, alpha dropped
    wide = tmp_path / "w.png"
    cv2.imwrite(str(wide), np.zeros((8, 24, 3), np.uint8))
    with pytest.raises(PanoramaError, match="24x8 is not a 2:1"):
        load_panorama(wide)


def test_motions_are_the_papers_block():
    moves = block_motions(2, 3)
    assert len({tuple(m) for m in moves}) == 35
    assert {tuple(m) for m in moves} == {(de, da) for de in range(-2, 3) for da in range(-3, 4)}


def test_library_call_returns_a_summary(pano_root, tmp_path):
    config = Sun360Config(backbone="pixels", view_size=16, grid=(3, 4), workers=0)
    summary = prepare_sun360(pano_root, tmp_path / "p.h5", config, quiet=True)
    assert summary.sizes == open_viewgrid(tmp_path / "p.h5").sizes
    assert summary.manifest_path == tmp_path / "p.manifest.csv" and summary.resumed == 0
    assert open_viewgrid(tmp_path / "p.h5").meta.feature_dim == 192
