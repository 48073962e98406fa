"""Interleaved A/B of the training step (and of evaluation) against another checkout of lar.

A shared VM's speed drifts by tens of percent from minute to minute, so two codes are only
comparable when timed in the same minutes. This script imports this checkout's ``lar_cli`` and
the ``lar_cli`` of another checkout (``--other``, e.g. a worktree of an older commit) side by
side in one process, builds the look-ahead active RNN (T = 5) with each, and trains both in
alternating chunks of ``--episodes`` episodes (``train_epoch`` over a contiguous block of the
SUN360-scale train split; the order within a pair alternates too). It prints, per
configuration, each code's median seconds per 7200 episodes and the median and quartiles of
the per-pair ratio this / other.

With ``--eval``, the other code's model is copied into this code's (see
:func:`copy_weights`), both evaluate the same validation episodes with ``answer`` (greedy),
and the script prints the largest difference of their log-posteriors, whether the moves
agree, and the interleaved episodes/s of ``episode_accuracy`` for both.

    git worktree add /tmp/lar-8882080 8882080
    PYTHONPATH=. python benchmarks/train_ab.py --data /tmp/sun360-scale.h5 --other /tmp/lar-8882080
"""

from __future__ import annotations

import argparse
import importlib
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import torch

from lar_cli.data.statistics import view_statistics
from lar_cli.data.synthetic import write_synthetic_viewgrid
from lar_cli.data.viewgrid import SplitData, open_viewgrid
from lar_cli.training import configs, loop

RECIPES = {  # as checkouts before the recipe named its config spell them
    "lookahead": {"policy": "learned", "memory": True, "lookahead": True},
    "random-recurrent": {"policy": "random", "memory": True, "lookahead": False},
}


def recipe_of(code: ModuleType, recipe: str, hp: object) -> object:
    """A checkout's Recipe of the look-ahead or random-recurrent method: this one's names the
    config ``hp`` is of (the network's parts follow from it), older ones take the parts as flags."""
    flags = RECIPES[recipe]
    if "config" in code.Recipe.__dataclass_fields__:
        return code.Recipe(type(hp), moves=None if flags["policy"] == "learned" else flags["policy"])
    return code.Recipe(**flags)


Options = Callable[[str, int, int], object]  # (recipe, batch size, episodes per epoch) -> the loop's options


def options_of(package_configs: ModuleType | None, package_defaults: ModuleType | None) -> Options:
    """The SUN360 defaults of a checkout's look-ahead or random-recurrent method, with the batch
    size and epoch size set: a typed config where the checkout has ``training.configs``, the
    plain dict of ``training.defaults`` in checkouts from before it."""

    def options(recipe: str, batch: int, episodes: int) -> object:
        sizes = {"batch_size": batch, "min_epoch_episodes": episodes}
        if package_configs is not None:
            family = package_configs.LookaheadConfig if recipe == "lookahead" else package_configs.MemoryConfig
            return family.for_kind("sun360").with_values(sizes, "train_ab")
        learned = recipe == "lookahead"
        return {**package_defaults.neural_defaults("sun360", True, learned, learned), **sizes}

    return options


def import_other(root: Path) -> tuple[ModuleType, Options]:
    """The training loop module of the ``lar_cli`` package under ``root``, imported beside this
    one, and how that checkout spells a method's options.

    Both packages are called ``lar_cli`` and import themselves by that name, so this one's
    modules are set aside while the other's are imported, then put back; the other's modules
    keep references to each other and stay usable.
    """
    ours = {name: module for name, module in sys.modules.items() if name.split(".")[0] == "lar_cli"}
    for name in ours:
        del sys.modules[name]
    sys.path.insert(0, str(root))
    try:
        other = importlib.import_module("lar_cli.training.loop")
        try:
            other_options = options_of(importlib.import_module("lar_cli.training.configs"), None)
        except ModuleNotFoundError:
            other_options = options_of(None, importlib.import_module("lar_cli.training.defaults"))
    finally:
        sys.path.remove(str(root))
        for name in [name for name in sys.modules if name.split(".")[0] == "lar_cli"]:
            del sys.modules[name]
        sys.modules.update(ours)
    if Path(other.__file__).resolve().is_relative_to(Path(loop.__file__).resolve().parents[2]):
        raise SystemExit(f"--other {root} did not provide its own lar_cli")
    return other, other_options


def block(split: SplitData, lo: int, hi: int) -> SplitData:
    """Instances lo..hi of a split, without copying the features (a contiguous slice is a view)."""
    valid = None if split.valid is None else split.valid[lo:hi]
    return SplitData(split.feats[lo:hi], split.labs[lo:hi], split.ids[lo:hi], valid)


def quartiles(values: list[float]) -> tuple[float, float, float]:
    q1, median, q3 = statistics.quantiles(values, n=4) if len(values) > 1 else (values[0],) * 3
    return q1, median, q3


class Contender:
    """One code's model and optimizer, trained chunk by chunk. Each code steps episodes with its
    own ``ViewGridEnv`` (the environment's interface changes between checkouts)."""

    def __init__(self, code: ModuleType, recipe: str, hp: object, split: SplitData, meta, statistics_: tuple):
        torch.manual_seed(0)
        self.code, self.hp, self.meta = code, hp, meta
        env = code.ViewGridEnv(split, meta)
        self.model = code.ActiveRecognizer(code.build_spec(recipe_of(code, recipe, hp), hp, env, 5))
        self.model.sensor.set_standardisation(*statistics_)
        self.optimizer = code.make_optimizer(self.model, hp)
        self.generator = torch.Generator().manual_seed(0)
        self.seconds: list[float] = []

    def env(self, split: SplitData):
        return self.code.ViewGridEnv(split, self.meta)

    def chunk(self, split: SplitData, majority: int) -> float:
        env = self.env(split)
        began = time.perf_counter()
        self.code.train_epoch(self.model, self.optimizer, env, self.hp, 5, majority, self.generator)
        self.seconds.append(time.perf_counter() - began)
        return self.seconds[-1]


def copy_weights(source: torch.nn.Module, target: torch.nn.Module) -> None:
    """Load ``source``'s weights into ``target``; older code's ``Dense`` layers stored their
    weight (in, out), ``nn.Linear`` stores it (out, in)."""
    transposed = {f"{name}.weight" for name, module in source.named_modules() if type(module).__name__ == "Dense"}
    state = target.state_dict()
    for name, value in source.state_dict().items():
        state[name].copy_(value.T if name in transposed else value)


def compare_evaluation(ours: Contender, other: Contender, val: SplitData, rounds: int) -> None:
    """Same weights, same episodes: the largest log-posterior difference, the moves, and throughput."""
    copy_weights(other.model, ours.model)
    envs = {id(ours): ours.env(val), id(other): other.env(val)}
    instances, starts = loop.fixed_episodes(envs[id(ours)], 4, 0, "cpu")
    outputs = []
    for contender in (ours, other):
        generator = torch.Generator().manual_seed(0)
        episodes = (instances[:2048], starts[:2048], 5, True, generator)
        outputs.append(contender.code.answer(contender.model, envs[id(contender)], *episodes))
    (mine, _, my_moves), (theirs, _, their_moves) = outputs
    print(
        f"evaluation, same weights, 2048 episodes: max |log p difference| {(mine - theirs).abs().max():.2e},"
        f" moves equal: {bool(torch.equal(my_moves, their_moves))}"
    )
    rates: dict[str, list[float]] = {"this": [], "other": []}
    for r in range(rounds):
        pair = [("this", ours), ("other", other)]
        for label, contender in pair if r % 2 == 0 else pair[::-1]:
            began = time.perf_counter()
            contender.code.episode_accuracy(contender.model, envs[id(contender)], instances, starts, 5, "step", 0)
            rates[label].append(len(instances) / (time.perf_counter() - began))
    ratio = [a / b for a, b in zip(rates["this"], rates["other"])]
    q1, median, q3 = quartiles(ratio)
    print(
        f"evaluation episodes/s ({len(instances)} episodes, {rounds} rounds): this"
        f" {statistics.median(rates['this']):.0f}, other {statistics.median(rates['other']):.0f},"
        f" ratio this/other {median:.2f} ({q1:.2f}-{q3:.2f})"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("/tmp/lar-sun360-scale.h5"))
    parser.add_argument("--other", type=Path, required=True, help="root of the other checkout")
    parser.add_argument(
        "--configs",
        default="1:32:lookahead,1:256:lookahead,1:32:random-recurrent",
        help="threads:batch:recipe, comma-separated",
    )
    parser.add_argument("--episodes", type=int, default=1280, help="episodes per chunk")
    parser.add_argument("--pairs", type=int, default=16, help="chunks per code and configuration")
    parser.add_argument("--eval", type=int, default=0, metavar="ROUNDS", help="also compare evaluation")
    args = parser.parse_args()
    other_code, other_options = import_other(args.other)
    our_options = options_of(configs, None)
    if not args.data.is_file():
        print(f"writing {args.data} (8992 x 12 x 12 x 1024 float16) ...", flush=True)
        write_synthetic_viewgrid(args.data, instances=8992, classes=26, grid=(12, 12), dim=1024)
    grid = open_viewgrid(args.data)
    train = grid.load_split("train")
    statistics_of_views = view_statistics(train)
    majority = int(torch.bincount(torch.from_numpy(train.labs)).argmax())
    print(f"this: {loop.__file__}\nother: {other_code.__file__}")
    print(
        "| threads | batch | recipe | other, s per 7200 episodes (median) | this |"
        " ratio this/other (median, quartiles) |"
    )
    print("|---|---|---|---|---|---|")
    evaluated = None  # the first look-ahead pair, trained a little, for --eval
    for config in args.configs.split(","):
        threads, batch, recipe = config.split(":")
        torch.set_num_threads(int(threads))
        contenders = [
            Contender(code, recipe, options(recipe, int(batch), args.episodes), train, grid.meta, statistics_of_views)
            for code, options in ((loop, our_options), (other_code, other_options))
        ]
        if recipe == "lookahead" and evaluated is None:
            evaluated = contenders
        ratios = []
        for pair in range(args.pairs):
            lo = (pair * args.episodes) % (len(train) - args.episodes)
            chunk = block(train, lo, lo + args.episodes)
            order = contenders if pair % 2 == 0 else contenders[::-1]
            seconds = {id(c): c.chunk(chunk, majority) for c in order}
            ratios.append(seconds[id(contenders[0])] / seconds[id(contenders[1])])
        per_7200 = [7200 / args.episodes * statistics.median(c.seconds) for c in contenders]
        q1, median, q3 = quartiles(ratios)
        print(
            f"| {threads} | {batch} | {recipe} | {per_7200[1]:.2f} | {per_7200[0]:.2f} |"
            f" {median:.2f} ({q1:.2f}-{q3:.2f}) |",
            flush=True,
        )
    if args.eval and evaluated is not None:
        torch.set_num_threads(1)
        compare_evaluation(*evaluated, grid.load_split("val"), args.eval)


if __name__ == "__main__":
    main()
