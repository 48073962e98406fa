"""How fast the prior active methods evaluate a SUN360-scale test split, batched vs one by one.

Builds random features of SUN360's shape (12x12 grid, 1024-d, 26 classes, 35 moves, T=5),
a per-pose classifier bank with random weights and an evidence pool of the default size, then
times the agent's batched rollouts over every (instance, start) pair of a subset of instances
from the 36 evaluation starts, and the same agent run one episode at a time on a few episodes
(the naive loop) in the same process. It also times one training epoch of the classifier bank
on a subset and extrapolates. Speed does not depend on the classifiers' values (except through
how soon Transinformation stops), so random weights measure the real code paths.

    PYTHONPATH=. python benchmarks/prior.py [--instances 300 --naive-episodes 24 --threads 2]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
import torch

from lar_cli.core.runs import RunDir
from lar_cli.data.motions import block_motions
from lar_cli.data.viewgrid import GridSpec, SplitData, ViewGridMeta
from lar_cli.env import ViewGridEnv
from lar_cli.methods import get_method
from lar_cli.methods.perpose import EvidencePool, PerPoseBank, train_bank
from lar_cli.methods.prior import InformationGainAgent

SUN360_TEST, SUN360_TRAIN = 1800, 6474  # ~20% / ~72% of 8992 panoramas


def random_split(n: int, grid: int, feat_dim: int, n_classes: int, rng: np.random.Generator) -> SplitData:
    """Non-negative random features (like CNN activations), float16 as in a view-grid file."""
    feats = np.abs(rng.standard_normal((n, grid, grid, feat_dim), dtype=np.float32)).astype(np.float16)
    return SplitData(feats, rng.integers(0, n_classes, n), [str(i) for i in range(n)])


def random_agent(args: argparse.Namespace, name: str, rng: np.random.Generator) -> InformationGainAgent:
    """An agent with the method's switches and defaults, random classifiers and pool."""
    method = get_method(name)
    defaults = method.config_class.for_kind("sun360")
    n_poses, per_class = args.grid * args.grid, defaults.mc_pool_per_class
    gen = torch.Generator().manual_seed(0)
    bank = PerPoseBank(
        torch.randn((n_poses, args.feature_dim, args.classes), generator=gen) * 0.05,
        torch.zeros((n_poses, args.classes)),
        torch.ones(args.feature_dim),
        torch.ones(args.feature_dim),
    )
    n_pool = per_class * args.classes
    log_post = torch.log_softmax(torch.randn((n_pool, n_poses, args.classes), generator=gen) * 2, -1)
    pool = EvidencePool.from_labels(
        log_post, torch.ones((n_pool, n_poses), dtype=torch.bool), torch.arange(n_pool) % args.classes, args.classes
    )
    return InformationGainAgent(
        bank,
        pool,
        torch.full((args.classes,), -float(np.log(args.classes))),
        method.fuse_views,
        method.early_stop,
        defaults.mc_samples,
        defaults.mc_chunk,
    )


def time_batched(agent: InformationGainAgent, env: ViewGridEnv, starts: torch.Tensor, args) -> float:
    """Episodes per second over every (instance, start) pair, in batches of ``--batch``."""
    instances = torch.arange(env.n_instances).repeat_interleave(len(starts))
    poses = starts.repeat(env.n_instances, 1)
    gen = torch.Generator().manual_seed(0)
    began = time.perf_counter()
    for lo in range(0, len(instances), args.batch):
        agent.rollout(env, instances[lo : lo + args.batch], poses[lo : lo + args.batch], args.T, generator=gen)
    return len(instances) / (time.perf_counter() - began)


def time_naive(agent: InformationGainAgent, env: ViewGridEnv, starts: torch.Tensor, args) -> float:
    """Episodes per second when each episode is its own rollout (a Python loop over episodes)."""
    gen = torch.Generator().manual_seed(0)
    began = time.perf_counter()
    for k in range(args.naive_episodes):
        instance = torch.tensor([k % env.n_instances])
        agent.rollout(env, instance, starts[k % len(starts)][None], args.T, generator=gen)
    return args.naive_episodes / (time.perf_counter() - began)


def time_training_epoch(args, rng: np.random.Generator) -> float:
    """Seconds of one classifier-bank epoch on ``--train-instances`` instances (the second
    epoch's, as the run logs it: the first pays torch's one-time optimiser imports)."""
    train = random_split(args.train_instances, args.grid, args.feature_dim, args.classes, rng)
    empty = random_split(0, args.grid, args.feature_dim, args.classes, rng)
    config = get_method("seqdp").config_class.for_kind("sun360").with_values({"epochs": 2}, "benchmark")
    with tempfile.TemporaryDirectory() as tmp:
        train_bank(RunDir(tmp), train, empty, args.classes, config, seed=0, quiet=True)
        return float(RunDir(tmp).read_metrics()[-1]["seconds"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--instances", type=int, default=300, help="test instances timed (batched)")
    parser.add_argument("--naive-episodes", type=int, default=24)
    parser.add_argument("--train-instances", type=int, default=256)
    parser.add_argument("--batch", type=int, default=4096, help="episodes per rollout call")
    parser.add_argument("--grid", type=int, default=12)
    parser.add_argument("--feature-dim", type=int, default=1024)
    parser.add_argument("--classes", type=int, default=26)
    parser.add_argument("--T", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--methods", default="seqdp,transinformation,transinformation-seqdp")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    meta = ViewGridMeta(
        "random",
        GridSpec(tuple(range(args.grid)), tuple(range(args.grid)), False, True),
        [str(c) for c in range(args.classes)],
        args.feature_dim,
        block_motions(2, 3),
        args.T,
    )
    env = ViewGridEnv(random_split(args.instances, args.grid, args.feature_dim, args.classes, rng), meta)
    starts = env.spread_starts(2)  # the 36 evaluation starts
    full = SUN360_TEST * len(starts)
    print(
        f"{args.instances} instances x {len(starts)} starts, {args.grid}x{args.grid} grid, "
        f"{args.feature_dim}-d, {env.n_moves} moves, T={args.T}, {args.threads} threads"
    )
    print(
        f"| method | batched episodes/s | naive episodes/s | speed-up | est. {SUN360_TEST}x{len(starts)} test episodes |"
    )
    print("| --- | ---: | ---: | ---: | ---: |")
    for name in args.methods.split(","):
        agent = random_agent(args, name, rng)
        naive = time_naive(agent, env, starts, args)
        batched = time_batched(agent, env, starts, args)
        print(f"| {name} | {batched:,.0f} | {naive:,.1f} | {batched / naive:,.0f}x | {full / batched / 60:.1f} min |")
    epoch = time_training_epoch(args, rng)
    print(
        f"classifier bank: one epoch on {args.train_instances} train instances {epoch:.1f} s; "
        f"est. {epoch * SUN360_TRAIN / args.train_instances / 60:.1f} min per epoch on {SUN360_TRAIN}"
    )


if __name__ == "__main__":
    main()
