"""Shared test helpers: run the CLI in-process or as a real subprocess."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner, Result

REPO = Path(__file__).resolve().parents[1]
FIXTURE_PANORAMAS = REPO / "tests" / "fixtures" / "panoramas"


def run_cli(*args: str, expect: int | None = 0) -> Result:
    """Invoke ``lar ARGS`` in-process; assert the exit status unless ``expect`` is None."""
    from lar_cli.cli.main import cli

    result = CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)
    if expect is not None:
        assert result.exit_code == expect, f"exit {result.exit_code}:\n{result.output}"
    return result


def lar_subprocess(*args: str, **kwargs) -> subprocess.Popen:
    """Start ``python -m lar_cli ARGS`` as a real process (for kill-and-resume tests)."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen(
        [sys.executable, "-m", "lar_cli", *map(str, args)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )


@pytest.fixture(autouse=True)
def no_downloads(monkeypatch) -> None:
    """Tests never reach the network: weights that are not cached are an error, not a download
    (tests/test_weights_download.py lifts this to download from local files)."""
    monkeypatch.setenv("LAR_OFFLINE", "1")


@pytest.fixture
def fixture_panoramas() -> Path:
    """The eight real CC0 panoramas kept in tests/fixtures/panoramas (sources in its README)."""
    if not FIXTURE_PANORAMAS.is_dir():
        pytest.fail(f"missing fixture panoramas at {FIXTURE_PANORAMAS}")
    return FIXTURE_PANORAMAS
