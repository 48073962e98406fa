"""The built-in benchmark's design check, over seeds: what its views tell one simple classifier.

For each seed, writes a features-only version-2 file of that seed (by default the size
tests/test_synthetic.py checks the properties on: 1300 instances, 10 classes, 64-d) and
measures, with ridge regression on the mean of an episode's views
(lar_cli.data.synthetic.design_check): every view pooled, one random view, the best single cell,
the best elevation row, the oracle's tours and the best open-loop sweep's at T = 3 and 5. Prints
the table; ``--results FILE`` writes the figures for docs/benchmark.md's marked table, which
``lar docs refresh`` renders from it.

    PYTHONPATH=. python benchmarks/design_check.py --seeds 0,1,2 --results docs/results/design-check.json
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from lar_cli.core.provenance import write_json_atomic
from lar_cli.data.synthetic import write_synthetic_viewgrid
from lar_cli.data.synthetic.design_check import design_measures, load_bench
from lar_cli.evaluation.results import made_now, measures_table


def measure(seed: int, instances: int, classes: int, dim: int, folder: Path) -> dict[str, float]:
    """The design measures of the file of ``seed``; the one random view is drawn from ``seed``."""
    path = folder / f"bench-{seed}.h5"
    write_synthetic_viewgrid(path, instances=instances, classes=classes, dim=dim, seed=seed, quiet=True)
    return design_measures(load_bench(path), np.random.default_rng(seed))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", default="0,1,2", help="comma-separated file seeds")
    parser.add_argument("--instances", type=int, default=1300)
    parser.add_argument("--classes", type=int, default=10)
    parser.add_argument("--dim", type=int, default=64)
    parser.add_argument("--results", type=Path, help="write the figures here (JSON)")
    args = parser.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]

    with tempfile.TemporaryDirectory() as folder:
        per_seed = [measure(seed, args.instances, args.classes, args.dim, Path(folder)) for seed in seeds]
    measures = [{"measure": name, "values": [m[name] for m in per_seed]} for name in per_seed[0]]
    print(measures_table(measures, seeds))
    if args.results:
        command = "python benchmarks/design_check.py " + " ".join(sys.argv[1:])
        settings = {"command": command, "seeds": seeds, "instances": args.instances, "classes": args.classes}
        write_json_atomic(args.results, {**made_now(), "settings": {**settings, "dim": args.dim}, "measures": measures})


if __name__ == "__main__":
    main()
