"""The prior rows' Monte Carlo contraction: today's products against the earlier form, in one run.

The information-gain agent spends most of an evaluation in :func:`fused_entropies`, three
contractions of every sampled piece of evidence with the belief. Until f8bd18e they were one
batched product of the gathered evidence (B, K, 2C) with a (B, 2C, 3) matrix holding zero blocks;
now they are two products with the evidence as the right-hand operand and no zero blocks. This
script rolls the agent (random classifiers and pool of SUN360's shape, the method's defaults,
benchmarks/prior.py's setting) over every (instance, start) pair of ``--instances`` instances,
alternating the two forms, and prints their seconds, the ratio of the medians and whether the
two chose the same poses and gave the same beliefs.

    PYTHONPATH=. python benchmarks/prior_contraction.py --instances 40 --rounds 3
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

import lar_cli.methods.prior as prior
from benchmarks._timing import alternating_medians, ratio_table, timed
from benchmarks.prior import random_agent, random_split
from lar_cli.data.motions import block_motions
from lar_cli.data.viewgrid import GridSpec, ViewGridMeta
from lar_cli.env import ViewGridEnv
from lar_cli.methods.base import Rollout


def earlier_fused_entropies(log_belief: torch.Tensor, terms: torch.Tensor) -> torch.Tensor:
    """The form before f8bd18e: one product with a (B, 2C, 3) projection holding zero blocks."""
    belief = log_belief.exp()
    zero = torch.zeros_like(belief)
    project = torch.stack(
        [torch.cat([belief, zero], 1), torch.cat([belief * log_belief, zero], 1), torch.cat([zero, belief], 1)],
        dim=2,
    )
    total, cross, self_info = torch.bmm(terms, project).unbind(-1)
    return torch.log(total) - (cross + self_info) / total


def roll_all(agent, env: ViewGridEnv, batch: int) -> list[Rollout]:
    """Rollouts (T = 5) of every (instance, start) pair, in batches, from one seeded generator."""
    starts = env.spread_starts(1)
    instances = torch.arange(env.n_instances).repeat_interleave(len(starts))
    poses = starts.repeat(env.n_instances, 1)
    generator = torch.Generator().manual_seed(0)
    return [
        agent.rollout(env, instances[lo : lo + batch], poses[lo : lo + batch], 5, generator=generator)
        for lo in range(0, len(instances), batch)
    ]


def with_form(form, agent, env: ViewGridEnv, batch: int, keep: dict[str, list[Rollout]], name: str):
    """A call that rolls every episode with ``form`` as the agent's contraction, keeping the rollouts."""

    def work() -> None:
        prior.fused_entropies = form  # the agent looks the function up at every call
        keep[name] = roll_all(agent, env, batch)

    return timed(work)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--instances", type=int, default=40)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--method", default="seqdp")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batch", type=int, default=4096, help="episodes per rollout call")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    shape = argparse.Namespace(grid=12, feature_dim=1024, classes=26)
    rng = np.random.default_rng(0)
    agent = random_agent(shape, args.method, rng)
    meta = ViewGridMeta(
        "random", GridSpec(tuple(range(12)), tuple(range(12)), False, True), [str(c) for c in range(26)], 1024,
        block_motions(2, 3), 5,
    )  # fmt: skip
    env = ViewGridEnv(random_split(args.instances, 12, 1024, 26, rng), meta)
    today = prior.fused_entropies
    rollouts: dict[str, list[Rollout]] = {}
    runs = {
        "earlier form (one product, zero blocks)": with_form(earlier_fused_entropies, agent, env, args.batch, rollouts, "earlier"),
        "today's fused_entropies": with_form(today, agent, env, args.batch, rollouts, "today"),
    }  # fmt: skip
    medians = alternating_medians(runs, args.rounds)
    prior.fused_entropies = today
    pairs = list(zip(rollouts["earlier"], rollouts["today"]))
    same_poses = all(torch.equal(a.poses, b.poses) for a, b in pairs)
    belief_gap = max(float((a.log_probs - b.log_probs).abs().max()) for a, b in pairs)
    episodes = sum(len(r.poses) for r in rollouts["today"])
    print(
        f"{args.method}: {episodes} episodes of T = 5, {args.threads} thread(s), median of {args.rounds} alternating rounds"
    )
    print(ratio_table("contraction", medians, "s (median)"))
    print(f"\nthe same poses: {same_poses}; largest difference of the beliefs: {belief_gap:.1e}")


if __name__ == "__main__":
    main()
