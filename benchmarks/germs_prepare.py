"""Time and peak memory of ``prepare_germs`` on GERMS-shaped input, against a naive baseline.

GERMS has 136 objects x (3 train + 3 test) videos with 4096-d features per frame. This script
writes such a release in MATLAB v7.3 layout (HDF5, transposed) with synthetic features, then, each
in a fresh process so peak RSS is its own, runs (a) the baseline every simple converter starts
with: loading the train and test feature matrices whole, and (b) ``prepare_germs``, which reads
only the frames that land in the grid, in blocks. It prints a table with the ratio.

    PYTHONPATH=. python benchmarks/germs_prepare.py [--frames 60] [--dim 4096] [--objects 136]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

REPO = Path(__file__).resolve().parents[1]


def write_release(folder: Path, objects: int, frames: int, dim: int) -> None:
    """train.mat and test.mat as MATLAB v7.3 writes them: arrays transposed, frames on axis 1."""
    rng = np.random.default_rng(0)
    for split in ("train", "test"):
        n = objects * 3 * frames
        joints = np.concatenate([np.sort(rng.uniform(0, 358, frames)) for _ in range(objects * 3)])
        labels = np.repeat(np.arange(objects), 3 * frames) + 1
        track = np.repeat(np.arange(objects * 3), frames)
        with h5py.File(folder / f"{split}.mat", "w", userblock_size=512) as handle:
            data = handle.create_dataset("data", shape=(dim, n), dtype=np.float32)
            for lo in range(0, n, 4096):
                hi = min(n, lo + 4096)
                data[:, lo:hi] = rng.random((dim, hi - lo), dtype=np.float32)
            handle["joints"] = joints[None]
            handle["labels"] = labels[None].astype(np.int32)
            handle["track"] = track[None].astype(np.int32)


BASELINE = """
import h5py, numpy as np, sys
for split in ("train", "test"):
    with h5py.File(f"{sys.argv[1]}/{split}.mat", "r") as h:
        x = np.asarray(h["data"][()]).T
    del x
"""

OURS = """
import sys
from lar_cli.data.germs import GermsConfig, prepare_germs
prepare_germs([sys.argv[1]], sys.argv[1] + "/out.h5", GermsConfig(), quiet=True)
"""

MEASURE = """
import resource, sys, time
code = sys.argv.pop(1)
start = time.perf_counter()
exec(compile(code, "<bench>", "exec"))
print(time.perf_counter() - start, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
"""


def measure(code: str, folder: Path) -> tuple[float, float]:
    """(seconds, peak RSS MiB) of ``code`` run in a fresh interpreter."""
    out = subprocess.run(
        [sys.executable, "-c", MEASURE, code, str(folder)],
        check=True,
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"},
    ).stdout.split()
    return float(out[-2]), float(out[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", type=int, default=136)
    parser.add_argument("--frames", type=int, default=60, help="frames per video")
    parser.add_argument("--dim", type=int, default=4096)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        start = time.perf_counter()
        write_release(folder, args.objects, args.frames, args.dim)
        size = sum(p.stat().st_size for p in folder.glob("*.mat")) / 2**20
        print(
            f"release: {args.objects} objects x 6 videos x {args.frames} frames x {args.dim}-d,"
            f" {size:.0f} MiB of v7.3 files (written in {time.perf_counter() - start:.1f} s)"
        )
        base = measure(BASELINE, folder)
        ours = measure(OURS, folder)
        out = folder / "out.h5"
        print("| step | seconds | peak RSS MiB |\n| --- | --- | --- |")
        print(f"| baseline: load both feature matrices whole | {base[0]:.2f} | {base[1]:.0f} |")
        print(
            f"| prepare_germs (read, bin, write {out.stat().st_size / 2**20:.0f} MiB) | {ours[0]:.2f} | {ours[1]:.0f} |"
        )
        print(f"| ratio ours / baseline | {ours[0] / base[0]:.2f} | {ours[1] / base[1]:.2f} |")
        print(json.dumps({"baseline": base, "prepare_germs": ours}))


if __name__ == "__main__":
    main()
