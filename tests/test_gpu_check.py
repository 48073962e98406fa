"""benchmarks/gpu_check.py, the one command that checks lar's CUDA paths: here, without a GPU,
its refusal and its whole run with the CPU standing in (--allow-cpu --tiny)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.conftest import REPO

STEPS = [
    "prepare",
    "prepare-baseline",
    "features",
    "train",
    "train-baseline",
    "grid",
    "epoch-lookahead",
    "epoch-look-around",
    "reproduce",
]


def gpu_check(*args: str) -> subprocess.CompletedProcess:
    """``python benchmarks/gpu_check.py ARGS`` from the repository root, as its docstring says,
    with no GPU visible (the CPU stand-in and the refusal are what can be tested anywhere)."""
    command = [sys.executable, str(REPO / "benchmarks" / "gpu_check.py"), *args]
    env = dict(os.environ, PYTHONPATH=str(REPO), CUDA_VISIBLE_DEVICES="")
    return subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True)


@pytest.mark.slow
def test_every_step_runs_and_is_reported_with_its_seconds(tmp_path):
    out = tmp_path / "check"
    done = gpu_check("--allow-cpu", "--tiny", "--out", str(out))
    assert done.returncode == 0, done.stdout + done.stderr
    report = json.loads((out / "gpu-check.json").read_text())
    assert [step["key"] for step in report["steps"]] == STEPS
    for step in report["steps"]:
        assert step["status"] == "ok" and step["error"] is None, step
        assert isinstance(step["seconds"], float) and step["seconds"] > 0, step
    epoch = next(step for step in report["steps"] if step["key"] == "epoch-lookahead")["figures"]
    assert epoch["target_s"] > 0 and epoch["baseline_s"] > 0
    assert report["environment"]["device"] == "cpu (--allow-cpu)" and report["environment"]["cpu"]
    page = (out / "gpu-check.md").read_text()
    assert "no figure here is a GPU's" in page and "random" in page
    assert all(step["title"] in page for step in report["steps"])


def test_without_cuda_it_refuses_in_one_line(tmp_path):
    done = gpu_check("--out", str(tmp_path / "check"))
    assert done.returncode != 0 and done.stdout == ""
    assert done.stderr.count("\n") == 1 and "no CUDA device here" in done.stderr and "--allow-cpu" in done.stderr
    assert not (tmp_path / "check").exists()


def test_an_earlier_report_is_not_overwritten(tmp_path):
    (tmp_path / "gpu-check.json").write_text("{}")
    done = gpu_check("--allow-cpu", "--out", str(tmp_path))
    assert done.returncode != 0 and done.stderr.count("\n") == 1 and "not a new or empty folder" in done.stderr
