"""torch.compile on a training epoch: the look-ahead active RNN's epoch eager against the same
epoch with its parts compiled (inductor), compile time included.

The fast rollout explores step by step without autograd and then replays the episode batched
with autograd (docs/training.md); both passes and the loss call the model's parts (SENSOR,
AGGREGATOR, CLASSIFIER bank, ACTOR, LOOKAHEAD), so those ``nn.Module``s are what is compiled
(``torch.compile(module)``, dynamic shapes off: a batch has a fixed size but for the last one).
Both models start from the same weights and see the same episodes; the first compiled epoch,
which compiles, is reported apart from the median of the later ones, and the end-to-end figure
is the whole run's seconds, compile included, as the issue asks (>= 1.3x to adopt ``--compile``).

    PYTHONPATH=$PWD python benchmarks/compile_step.py [--scenes 300] [--dim 388] [--epochs 4] [--threads 1]
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch

from benchmarks._grids import random_panorama_grid
from lar_cli.env import ViewGridEnv
from lar_cli.methods import get_method
from lar_cli.models import ActiveRecognizer
from lar_cli.training.configs import LookaheadConfig
from lar_cli.training.loop import build_spec, make_optimizer, train_epoch

PARTS = ("sensor", "aggregator", "classifier", "actor", "lookahead")


def compiled(model: ActiveRecognizer) -> ActiveRecognizer:
    """A copy of ``model`` whose parts run through torch.compile."""
    twin = copy.deepcopy(model)
    for name in PARTS:
        part = getattr(twin, name, None)
        if part is not None:
            setattr(twin, name, torch.compile(part, dynamic=False))
    return twin


def epochs(model: ActiveRecognizer, env: ViewGridEnv, config: LookaheadConfig, n: int) -> list[float]:
    """Seconds of each of ``n`` training epochs of ``model`` (the same seeded episodes each run)."""
    optimizer, generator = make_optimizer(model, config), torch.Generator().manual_seed(0)
    majority = int(torch.bincount(env.labels).argmax())
    seconds = []
    for _ in range(n):
        began = time.perf_counter()
        train_epoch(model, optimizer, env, config, 5, majority, generator)
        seconds.append(time.perf_counter() - began)
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=300)
    parser.add_argument("--dim", type=int, default=388)
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    split, meta = random_panorama_grid(args.scenes, args.dim, 10, 5)
    env = ViewGridEnv(split, meta)
    config = LookaheadConfig.for_kind("sun360")
    torch.manual_seed(0)
    model = ActiveRecognizer(build_spec(get_method("lookahead-active-rnn").recipe, config, env, 5))
    twin = compiled(model)
    eager, fast = epochs(model, env, config, args.epochs), epochs(twin, env, config, args.epochs)
    print(
        f"{args.scenes} scenes, {args.dim}-d, {env.n_moves} moves, T = 5, {args.epochs} epochs, {args.threads} thread(s)\n"
    )
    print("| look-ahead active RNN | first epoch s | later epochs s (median) | whole run s | eager / compiled |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, s in (("eager (baseline)", eager), ("torch.compile of its parts", fast)):
        ratio = sum(eager) / sum(s)
        print(f"| {name} | {s[0]:.2f} | {statistics.median(s[1:]):.2f} | {sum(s):.2f} | {ratio:.2f}x |")


if __name__ == "__main__":
    main()
