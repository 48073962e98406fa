"""The whole of Table 1 at the paper's scale, timed phase by phase: what a SUN360 user runs.

``lar reproduce`` on a features-only SUN360-scale view grid (8992 x 12 x 12 x 1024 by default):
every trainable row, ``--seeds`` seeds, ``--jobs`` local processes, then the evaluation of every
run (and its readout rows) from all 144 start poses of every test instance. Prints one table: per
phase and method, the runs, the summed job seconds and the wall seconds, and the total against
the target (a ratio: under 1 meets it).

    PYTHONPATH=. python benchmarks/sweep.py --data /tmp/sun360-scale.h5 --out /tmp/sweep --jobs 2

Finished runs are reused when rerun (as ``lar reproduce`` does), and their training time is then
not measured: the script says so. ``--seeds 1`` or ``--methods`` time a part and project the rest.
"""

from __future__ import annotations

import argparse
import collections
import time
from pathlib import Path

from lar_cli.app.reproduce import plan, run_jobs, write_results
from lar_cli.data.synthetic import write_synthetic_viewgrid
from lar_cli.evaluation import evaluate_runs


def make_data(path: Path, instances: int) -> float:
    """Write the features-only file when it is missing; the seconds it took (0 when reused)."""
    if path.is_file():
        return 0.0
    began = time.perf_counter()
    write_synthetic_viewgrid(path, instances=instances, quiet=True)
    return time.perf_counter() - began


def evaluate_all(run_dirs: list[Path], steps: tuple[int, ...], jobs: int) -> tuple[list[dict], dict[str, float]]:
    """Every run as its own method and as each readout of it, ``jobs`` runs at a time as ``lar
    reproduce`` does; the seconds each method's runs took, summed over runs."""
    seconds: collections.Counter = collections.Counter()
    records = evaluate_runs(run_dirs, steps, "all", quiet=True, jobs=jobs)
    for record in records:
        seconds[record["method"]] += float(record.get("seconds", 0.0))
    return records, dict(seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=Path("/tmp/sun360-scale.h5"))
    parser.add_argument("--out", type=Path, default=Path("/tmp/lar-sweep"))
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--methods", default="all")
    parser.add_argument("--instances", type=int, default=8992, help="of a file to write (SUN360: 8992)")
    parser.add_argument("--target-min", type=float, default=45.0, help="target wall time of the whole table")
    args = parser.parse_args()
    steps = (2, 3, 5)

    began = time.perf_counter()
    data_s = make_data(args.data, args.instances)
    jobs = plan([args.data], args.methods, args.seeds, args.out)
    train_began = time.perf_counter()
    outcome = run_jobs(jobs, n_jobs=args.jobs, quiet=True)
    train_wall = time.perf_counter() - train_began
    if outcome.failed:
        raise SystemExit(f"runs failed: {outcome.failed}")
    eval_began = time.perf_counter()
    records, eval_s = evaluate_all([j.run_dir for j in jobs], steps, args.jobs)
    write_results(records, args.out, steps, {"benchmark": "sweep", "seeds": args.seeds, "jobs": args.jobs})
    eval_wall = time.perf_counter() - eval_began
    total = time.perf_counter() - began

    per_method: dict[str, list[float]] = collections.defaultdict(list)
    for job in jobs:
        if job.name in outcome.done:
            per_method[job.method].append(outcome.done[job.name])
    print("| phase | method | runs | job seconds (sum) | wall seconds |\n|---|---|---|---|---|")
    print(f"| data | features-only file | 1 | {data_s:.0f} | {data_s:.0f} |")
    for method, seconds in per_method.items():
        print(f"| train | {method} | {len(seconds)} | {sum(seconds):.0f} | |")
    print(
        f"| train | all (--jobs {args.jobs}) | {len(outcome.done)} | {sum(outcome.done.values()):.0f} | {train_wall:.0f} |"
    )
    for method, seconds in eval_s.items():
        print(f"| eval | {method} | | {seconds:.0f} | |")
    print(
        f"| eval | all + tables (--jobs {args.jobs}) | {len(records)} | {sum(eval_s.values()):.0f} | {eval_wall:.0f} |"
    )
    print(
        f"| total | | | | {total:.0f} ({total / 60:.1f} min, {total / 60 / args.target_min:.2f}x the "
        f"{args.target_min:g}-minute target) |"
    )
    if outcome.skipped:
        print(f"\n{len(outcome.skipped)} runs were already finished in {args.out}: their training is not timed.")


if __name__ == "__main__":
    main()
