"""Validation accuracy at every step of every neural method over several seeds (a quick check).

Trains single-view, random-recurrent, active-rnn and lookahead-active-rnn for each seed on a
built-in synthetic view grid (written if missing), reads out the two readout rows as well,
and evaluates all on the **validation** split from random start poses with greedy moves. Prints
a Markdown table of mean +- standard error over seeds, and the training seconds per run.

This is the table to compare settings on (``--set``): anything chosen by looking at it is chosen
on validation, as the paper chose its hyper-parameters. The test split is not even opened unless
``--final-test`` asks for it, once the settings are fixed: it then prints a second table, headed
as the final test table, that must not feed back into any choice. (The full evaluation protocol
is ``lar eval``; this script only needs the training code.)

    PYTHONPATH=. python benchmarks/train_accuracy.py --seeds 5 --set baseline=majority
    PYTHONPATH=. python benchmarks/train_accuracy.py --seeds 5 --final-test   # settings fixed
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from lar_cli.app import train_run
from lar_cli.app.train import TRAINING_SPLITS
from lar_cli.data.synthetic import write_synthetic_viewgrid
from lar_cli.data.viewgrid import SPLITS, open_viewgrid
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


def split_accuracy(agent, env: ViewGridEnv, T: int, starts_per_instance: int) -> list[float]:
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
    parser.add_argument("--starts", type=int, default=8, help="random starts per instance")
    parser.add_argument(
        "--methods", default=",".join(TRAINED), help="comma-separated subset of the trained methods (default: all)"
    )
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], help="key=value for the methods that have the key"
    )
    parser.add_argument(
        "--final-test",
        action="store_true",
        help="also the test split's table, for settings already fixed on validation",
    )
    args = parser.parse_args()
    trained = [m for m in TRAINED if m in args.methods.split(",")]
    rows = [r for r in ROWS if r in trained or get_method(r).readout_of in trained]
    args.data = args.data or Path(f"/tmp/lar-synthetic-400-v{args.version}.h5")
    if not args.data.is_file():
        write_synthetic_viewgrid(
            args.data, instances=400, classes=10, grid=(12, 12), dim=128, quiet=True, version=args.version
        )
    splits = ("val", "test") if args.final_test else ("val",)
    grid = open_viewgrid(args.data, SPLITS if args.final_test else TRAINING_SPLITS)  # the test split unopened
    envs = {split: ViewGridEnv(grid.load_split(split), grid.meta) for split in splits}
    acc: dict[str, dict[str, list[list[float]]]] = {split: {row: [] for row in rows} for split in splits}
    seconds: dict[str, list[float]] = {m: [] for m in trained}
    for seed in range(args.seeds):
        for method in trained:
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
            for row in rows:
                if row == method or get_method(row).readout_of == method:
                    agent = get_method(row).load_agent(run)
                    for split, env in envs.items():
                        acc[split][row].append(split_accuracy(agent, env, args.T, args.starts))
        print(f"seed {seed} done", flush=True)
    print_table(f"{args.data}: VALIDATION accuracy (%) by step", acc["val"], args.T, args.seeds)
    print("\ntraining seconds per run: " + ", ".join(f"{m} {statistics.mean(s):.1f}" for m, s in seconds.items()))
    if args.final_test:
        print("\n" + "=" * 100)
        print("FINAL TABLE on the test split: report it, choose nothing by it (choices are made on the table above)")
        print_table(f"{args.data}: TEST accuracy (%) by step", acc["test"], args.T, args.seeds)


def print_table(title: str, acc: dict[str, list[list[float]]], T: int, seeds: int) -> None:
    """One split's Markdown table: every row's mean +- s.e. over the seeds at every step."""
    print(f"\n{title}, mean +- s.e. over {seeds} seeds\n")
    print("| method | " + " | ".join(f"t={t + 1}" for t in range(T)) + " |")
    print("|---" * (T + 1) + "|")
    for row in acc:
        cells = []
        for t in range(T):
            values = [100 * a[t] for a in acc[row]]
            se = statistics.stdev(values) / len(values) ** 0.5 if len(values) > 1 else 0.0
            cells.append(f"{statistics.mean(values):.1f} ± {se:.1f}")
        print(f"| {row} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
