"""Test accuracy at every step of every neural method over several seeds (a quick check).

Trains single-view, random-recurrent, active-rnn and lookahead-active-rnn for each seed on a
built-in synthetic view grid (written if missing), reads out the two readout rows as well,
and evaluates all on the test split from random start poses with greedy moves. Prints a
Markdown table of mean +- standard error over seeds, and the training seconds per run.
(The full evaluation protocol is ``lar eval``; this script only needs the training code.)

    PYTHONPATH=. python benchmarks/train_accuracy.py --seeds 5 --set baseline=majority
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from lar_cli.app import train_run
from lar_cli.data.synthetic import write_synthetic_viewgrid
from lar_cli.data.viewgrid import open_viewgrid
from lar_cli.env import ViewGridEnv
from lar_cli.methods import get_method

TRAINED = ("chance", "single-view", "random-recurrent", "active-rnn", "lookahead-active-rnn")
ROWS = (
    "chance",
    "single-view",
    "random-average",
    "random-recurrent",
    "active-rnn",
    "lookahead-active-rnn",
    "lookahead-active-rnn-average",
)


def test_accuracy(agent, env: ViewGridEnv, T: int, starts_per_instance: int) -> list[float]:
    """Greedy accuracy after each step from fixed random starts (seed 123) on every instance."""
    inst = torch.arange(env.n_instances).repeat(starts_per_instance)
    starts = env.random_starts(inst, torch.Generator().manual_seed(123))
    rollout = agent.rollout(env, inst, starts, T, generator=torch.Generator().manual_seed(1))
    return (rollout.log_probs.argmax(2) == env.labels[inst][:, None]).float().mean(0).tolist()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--version", type=int, default=1, help="benchmark version of the grid written (its recorded figures used 1)"
    )
    parser.add_argument("--data", type=Path, default=None, help="default: /tmp/lar-synthetic-400-vVERSION.h5")
    parser.add_argument("--out", type=Path, default=Path("/tmp/lar-train-accuracy"))
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--T", type=int, default=5)
    parser.add_argument("--starts", type=int, default=8, help="random starts per test instance")
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], help="key=value for the methods that have the key"
    )
    args = parser.parse_args()
    args.data = args.data or Path(f"/tmp/lar-synthetic-400-v{args.version}.h5")
    if not args.data.is_file():
        write_synthetic_viewgrid(
            args.data, instances=400, classes=10, grid=(12, 12), dim=128, quiet=True, version=args.version
        )
    grid = open_viewgrid(args.data)
    env = ViewGridEnv(grid.load_split("test"), grid.meta)
    acc: dict[str, list[list[float]]] = {row: [] for row in ROWS}
    seconds: dict[str, list[float]] = {m: [] for m in TRAINED}
    for seed in range(args.seeds):
        for method in TRAINED:
            impl = get_method(method)
            keys = impl.config_class.keys()
            sets = [s for s in args.overrides if s.split("=")[0] in keys]
            began = time.perf_counter()
            run = train_run(
                args.data,
                method,
                args.out / f"{method}-{seed}",
                seed=seed,
                T=args.T,
                overrides=sets,
                overwrite=True,
                quiet=True,
            )
            seconds[method].append(time.perf_counter() - began)
            for row in ROWS:
                if row == method or get_method(row).readout_of == method:
                    agent = get_method(row).load_agent(run)
                    acc[row].append(test_accuracy(agent, env, args.T, args.starts))
        print(f"seed {seed} done", flush=True)
    print(f"\n{args.data}: test accuracy (%) by step, mean +- s.e. over {args.seeds} seeds\n")
    print("| method | " + " | ".join(f"t={t + 1}" for t in range(args.T)) + " |")
    print("|---" * (args.T + 1) + "|")
    for row in ROWS:
        cells = []
        for t in range(args.T):
            values = [100 * a[t] for a in acc[row]]
            se = statistics.stdev(values) / len(values) ** 0.5 if len(values) > 1 else 0.0
            cells.append(f"{statistics.mean(values):.1f} ± {se:.1f}")
        print(f"| {row} | " + " | ".join(cells) + " |")
    print("\ntraining seconds per run: " + ", ".join(f"{m} {statistics.mean(s):.1f}" for m, s in seconds.items()))


if __name__ == "__main__":
    main()
