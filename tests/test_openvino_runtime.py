"""``--runtime``: OpenVINO features interchangeable with torch's on real panoramas, the runtime
recorded and pinned by a job, and clear answers when OpenVINO is missing or cannot convert."""

from __future__ import annotations

import importlib.util
import json
import re
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from lar_cli.core.errors import LarError
from lar_cli.data.features import TorchExtractor, build_extractor, resolve_runtime
from lar_cli.data.projection import project_views, sun360_grid
from lar_cli.data.sun360 import PartStore, Sun360Config
from lar_cli.data.viewgrid import SPLITS, open_viewgrid
from tests.conftest import FIXTURE_PANORAMAS, run_cli

# GoogLeNet with seeded random weights on 32-px views of a 2 x 3 grid: 48 views for 8 panoramas
GOOGLENET = ("--weights", "random", "--view-size", "32", "--grid", "2x3", "--workers", "0", "--quiet")
INSTALL_HINT = "pip install 'lar[openvino]'"


def _cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a, b = a.reshape(-1, a.shape[-1]).astype(np.float32), b.reshape(-1, b.shape[-1]).astype(np.float32)
    return (a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)


def _fixture_views(size: int = 32) -> np.ndarray:
    """The eight fixture panoramas as 2 x 3 grids of RGB views (48, size, size, 3)."""
    views = []
    for path in sorted(FIXTURE_PANORAMAS.glob("*.jpg")):
        pano = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
        views.append(project_views(pano, sun360_grid(2, 3), 45.0, (size, size)).reshape(-1, size, size, 3))
    return np.concatenate(views)


@pytest.fixture
def pano_root(tmp_path) -> Path:
    """The fixture panoramas in two categories."""
    root = tmp_path / "panos"
    for i, path in enumerate(sorted(FIXTURE_PANORAMAS.glob("*.jpg"))):
        folder = root / ("indoor" if i % 2 else "outdoor")
        folder.mkdir(parents=True, exist_ok=True)
        shutil.copy(path, folder)
    return root


@pytest.fixture
def no_openvino(monkeypatch) -> None:
    """A Python in which ``import openvino`` fails, as where the extra is not installed."""
    monkeypatch.setitem(sys.modules, "openvino", None)


@pytest.fixture
def unconvertible(monkeypatch) -> None:
    """OpenVINO that cannot convert the network (an operation its frontend does not know)."""
    ov = pytest.importorskip("openvino")

    def refuse(*args, **kwargs):
        raise RuntimeError("Exception from src/frontends/pytorch: aten::mystery is not supported\n  at line 12")

    monkeypatch.setattr(ov, "convert_model", refuse)


# ------------------------------------------------------------------------------- unit by unit


def test_openvino_features_match_torch_on_the_fixture_views(tmp_path):
    pytest.importorskip("openvino")
    views = _fixture_views()
    torch_ext = TorchExtractor("googlenet", weights="random", seed=3)
    ov_ext = build_extractor("googlenet", weights="random", seed=3, runtime="openvino", cache_dir=tmp_path / "cache")
    assert (ov_ext.runtime, ov_ext.dim, ov_ext.weights_label) == ("openvino", 1024, "random (seed 3)")
    assert re.fullmatch(r"openvino 20\S+ \((bf16|f32), cpu\)", ov_ext.runtime_label)
    feats = ov_ext.submit(views, 16)()
    assert feats.shape == (48, 1024) and feats.dtype == np.float32
    assert _cosine(feats, torch_ext.submit(views, 16)()).min() > 0.999
    # fixed batches: one panorama's features do not depend on what else was in flight
    later = ov_ext.submit(views[:6], 4)
    np.testing.assert_array_equal(ov_ext.submit(views[6:12], 4)(), ov_ext.submit(views[6:12], 4)())
    np.testing.assert_array_equal(later(), np.concatenate([ov_ext(views[:4]), ov_ext(views[4:6])]))
    assert any((tmp_path / "cache").iterdir())  # the compiled network, for a resumed job


def test_auto_runtime_is_openvino_on_cpu_when_installed_and_torch_on_cuda():
    expected = "openvino" if importlib.util.find_spec("openvino") else "torch"
    assert resolve_runtime("auto", "cpu", "googlenet") == expected
    assert resolve_runtime("auto", "cuda", "googlenet") == "torch"
    assert resolve_runtime("torch", "cpu", "googlenet") == "torch"
    assert resolve_runtime("auto", "cpu", "hog") == "numpy"
    with pytest.raises(LarError, match="backbone 'hog' runs no network; drop --runtime"):
        resolve_runtime("openvino", "cpu", "hog")
    with pytest.raises(LarError, match="runs on the CPU; use --runtime torch with --device cuda"):
        resolve_runtime("openvino", "cuda:0", "googlenet")
    with pytest.raises(LarError, match="unknown runtime 'tpu'"):
        resolve_runtime("tpu", "cpu", "googlenet")
    with pytest.raises(LarError, match="--runtime must be one of auto, torch, openvino"):
        Sun360Config(runtime="tpu")


def test_without_openvino_auto_is_torch_and_explicit_names_the_extra(no_openvino):
    assert resolve_runtime("auto", "cpu", "googlenet") == "torch"
    with pytest.raises(LarError, match=r"--runtime openvino needs the openvino package: pip install 'lar\[openvino\]'"):
        resolve_runtime("openvino", "cpu", "googlenet")


def test_unconvertible_network_falls_back_to_torch_with_one_warning(unconvertible, capsys):
    ext = build_extractor("googlenet", weights="random", precision="fp32", runtime="auto")
    assert isinstance(ext, TorchExtractor) and ext.runtime == "torch"
    warning = capsys.readouterr().err.strip()
    assert warning.splitlines() == [
        "warning: OpenVINO cannot run backbone 'googlenet' (Exception from src/frontends/pytorch: "
        "aten::mystery is not supported); running it with torch"
    ]


# --------------------------------------------------------------------------------- end to end


@pytest.mark.slow
def test_openvino_job_matches_torch_records_its_runtime_and_pins_it(pano_root, tmp_path, monkeypatch):
    pytest.importorskip("openvino")
    with_ov, with_torch = tmp_path / "ov.h5", tmp_path / "torch.h5"
    keep_parts = monkeypatch.context()
    with keep_parts as patch:  # the first job keeps its parts, as if killed before the end
        patch.setattr(PartStore, "remove", lambda self: None)
        run_cli("prepare", "sun360", pano_root, with_ov, *GOOGLENET, "--runtime", "openvino")
    run_cli("prepare", "sun360", pano_root, with_torch, *GOOGLENET, "--runtime", "torch")
    ov_grid, torch_grid = open_viewgrid(with_ov), open_viewgrid(with_torch)
    assert ov_grid.meta.extra["runtime"].startswith("openvino 20")
    assert torch_grid.meta.extra["runtime"].startswith("torch ")
    assert '"runtime": "openvino"' in ov_grid.meta.provenance["config"]
    a, b = (np.concatenate([grid.load_split(s).feats for s in SPLITS]) for grid in (ov_grid, torch_grid))
    assert a.shape == b.shape == (8, 2, 3, 1024) and _cosine(a, b).min() > 0.999
    parts = tmp_path / "ov.h5.parts"
    assert any((parts / "openvino-cache").iterdir())

    with_ov.unlink()  # resume the kept job: another runtime would mix features, so it is refused
    refused = run_cli("prepare", "sun360", pano_root, with_ov, *GOOGLENET, "--runtime", "torch", expect=2)
    assert "runtime: openvino, now torch" in refused.output and len(refused.output.strip().splitlines()) == 1
    resumed = run_cli("prepare", "sun360", pano_root, with_ov, *GOOGLENET[:-1])  # auto: openvino again
    assert "resumed: 8 panoramas were already done" in resumed.output and not parts.exists()


def test_explicit_openvino_without_the_package_fails_before_any_work(pano_root, tmp_path, no_openvino):
    result = run_cli("prepare", "sun360", pano_root, tmp_path / "o.h5", *GOOGLENET, "--runtime", "openvino", expect=2)
    assert result.output.strip().splitlines() == [
        f"Error: --runtime openvino needs the openvino package: {INSTALL_HINT}"
    ]
    assert not (tmp_path / "o.h5.parts").exists()


def test_explicit_openvino_that_cannot_convert_is_a_one_line_error(pano_root, tmp_path, unconvertible):
    result = run_cli("prepare", "sun360", pano_root, tmp_path / "o.h5", *GOOGLENET, "--runtime", "openvino", expect=2)
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and "OpenVINO cannot run backbone 'googlenet'" in lines[0]
    assert lines[0].endswith("use --runtime torch")


def test_merged_shards_name_every_runtime_that_computed_them(pano_root, tmp_path, monkeypatch):
    import lar_cli.data.features as features

    fast = ("--backbone", "hog", "--view-size", "16", "--grid", "2x3", "--workers", "0", "--quiet")
    run_cli("prepare", "sun360", pano_root, tmp_path / "s1.h5", *fast, "--shard", "1/2")
    # the other shard as if on a GPU node: another runtime, features that agree closely
    other = lambda: features.HogExtractor(runtime_label="torch 9.9 (bf16, cuda)")  # noqa: E731
    monkeypatch.setitem(features.WEIGHT_FREE, "hog", other)
    run_cli("prepare", "sun360", pano_root, tmp_path / "s2.h5", *fast, "--shard", "2/2")
    run_cli("prepare", "merge", tmp_path / "s1.h5", tmp_path / "s2.h5", tmp_path / "all.h5")
    runtime = open_viewgrid(tmp_path / "all.h5").meta.extra["runtime"]
    assert re.fullmatch(r"numpy \S+ \+ torch 9\.9 \(bf16, cuda\)", runtime)


def test_a_job_begun_before_runtimes_were_pinned_resumes_with_torch_only(tmp_path):
    out = tmp_path / "o.h5"
    job = {"config": {"view_size": 224}, "manifest_sha256": "m", "weights_sha256": ""}
    (tmp_path / "o.h5.parts").mkdir()
    (tmp_path / "o.h5.parts" / "job.json").write_text(json.dumps(job))  # as lar wrote it then
    PartStore(out, {**job, "runtime": "torch"})  # it ran torch: resumes
    with pytest.raises(LarError, match=r"o\.h5\.parts: holds an unfinished job .*\(runtime: torch, now openvino\)"):
        PartStore(out, {**job, "runtime": "openvino"})
