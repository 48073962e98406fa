"""Settings compared on the validation split: each variant of a method trained by ``lar train``.

For every data file, seed and variant (a name and the ``--set`` options it changes), trains the
method with the real command and reads its ``metrics.jsonl``: the validation score at step T of
the run's best epoch (accuracy, or the look-around completion error), the epoch it came at, the
epochs run and the seconds spent, and at that epoch the training score at T (how well it knows
its training scenes) and the share of the greedy validation moves its most frequent move takes
(a learned policy that has settled on one move: 100 %). Nothing here opens the test split, so
whatever is chosen by looking at its table is chosen on validation. ``--link KEY=DIR/VARIANT`` sets the option KEY of
every run to the same seed's run of an earlier study (DIR/<data stem>/VARIANT/seed<S>): the
look-around run a transferred policy comes from (``policy_from``), or a sidekick's run.

    PYTHONPATH=$PWD python benchmarks/validation_study.py lar-out/data/*.h5 --method look-around \\
        --variant sgd: --variant adam:optimizer=adam,lr=0.001,weight_decay=0 --seeds 2 --out study
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from lar_cli.core.runs import RunDir


def parse_variant(text: str) -> tuple[str, list[str]]:
    """``name:key=v,key=v`` as its name and its ``--set`` arguments."""
    name, _, sets = text.partition(":")
    return name, [arg for pair in sets.split(",") if pair for arg in ("--set", pair)]


def train(data: Path, method: str, seed: int, sets: list[str], out: Path) -> None:
    """One ``lar train`` run (resumed where it was left; a finished one is kept)."""
    if RunDir(out).is_finished():
        return
    command = [sys.executable, "-m", "lar_cli", "train", str(data), "--method", method, "--seed", str(seed)]
    command += ["--out", str(out), "--quiet", *sets]
    if out.exists():
        command.append("--resume")
    subprocess.run(command, check=True)


def linked(link: str, data: Path, seed: int) -> str:
    """``KEY=DIR/VARIANT`` as the ``--set`` value naming that study's run of ``data`` and ``seed``."""
    key, _, where = link.partition("=")
    study, variant = Path(where).parent, Path(where).name
    return f"{key}={(study / data.stem / variant / f'seed{seed}').resolve()}"


def summary(out: Path) -> dict[str, float | None]:
    """The run's best validation score at step T (by its own rule), the epochs and seconds, and at
    that epoch the training score at T and, for a learned policy, the share of the greedy
    validation moves its most frequent move takes (near 1: the policy has settled on one move)."""
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines() if line.strip()]
    key = "val_error" if "val_error" in records[0] else "val_acc"
    at_T = [r[key][-1] if isinstance(r[key], list) else r[key] for r in records]
    best = min(range(len(at_T)), key=at_T.__getitem__) if key == "val_error" else at_T.index(max(at_T))
    train = records[best].get(key.replace("val_", "train_"), [float("nan")])
    moves = records[best].get("val_move_hist") or []
    return {
        "score": at_T[best],
        "best_epoch": best + 1,
        "epochs": len(records),
        "seconds": sum(r["seconds"] for r in records),
        "train_score": train[-1] if isinstance(train, list) else train,
        "top_move": max(moves) / sum(moves) if sum(moves) else None,  # None: no learned policy
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", nargs="+", type=Path)
    parser.add_argument("--method", required=True)
    parser.add_argument("--variant", action="append", required=True, help="NAME:key=v,key=v (repeatable)")
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--link", action="append", default=[], help="KEY=DIR/VARIANT: an earlier study's runs")
    args = parser.parse_args()
    variants = [parse_variant(v) for v in args.variant]
    runs = []
    for data in args.data:
        for name, sets in variants:
            for seed in range(args.seeds):
                out = args.out / data.stem / name / f"seed{seed}"
                links = [arg for link in args.link for arg in ("--set", linked(link, data, seed))]
                runs.append((data, seed, sets + links, out))
    with ThreadPoolExecutor(args.jobs) as pool:
        list(pool.map(lambda r: train(r[0], args.method, r[1], r[2], r[3]), runs))
    print(
        f"| data | variant | {args.method}: validation score at T (mean ± s.e.) | training score at T | best epoch "
        "| epochs | seconds | top validation move |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for data in args.data:
        for name, _ in variants:
            rows = [summary(args.out / data.stem / name / f"seed{s}") for s in range(args.seeds)]
            scores = [r["score"] for r in rows]
            sem = statistics.stdev(scores) / len(scores) ** 0.5 if len(scores) > 1 else 0.0
            mean = {k: statistics.mean(r[k] for r in rows) for k in ("best_epoch", "epochs", "seconds", "train_score")}
            top = [r["top_move"] for r in rows if r["top_move"] is not None]
            print(
                f"| {data.stem} | {name} | {statistics.mean(scores):.2f} ± {sem:.2f} | {mean['train_score']:.2f} "
                f"| {mean['best_epoch']:.1f} | {mean['epochs']:.1f} | {mean['seconds']:.0f} "
                f"| {f'{100 * min(top):.0f}-{100 * max(top):.0f} %' if top else '–'} |"
            )


if __name__ == "__main__":
    main()
