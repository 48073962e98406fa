"""The evaluation protocol: which episodes a trained run is scored on, and how they are batched.

Every method is scored the same way so its row in the table is comparable with the others:
every instance of the split scored (the test split; ``lar eval --split val`` the validation
split, by the same protocol) is started from a fixed, seeded set of poses, the agent runs its T steps,
and the accuracy of its belief is counted after every step 1..T (so one evaluation answers
"T=2", "T=3" and "T=5"). Episodes are run in chunks of (instance, start) pairs, so memory stays
bounded while no Python loop runs over single episodes.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import asdict, dataclass
from typing import Any

import torch

from lar_cli.core.errors import LarError
from lar_cli.core.progress import progress
from lar_cli.env import ViewGridEnv
from lar_cli.methods.base import Agent

START_SETS = ("all", "spread")
SPREAD_STRIDE = 2  # later code by the paper's group: every second elevation and azimuth


@dataclass(frozen=True)
class Protocol:
    """How a run is evaluated; stored with every cached result, which it invalidates when changed.

    ``starts`` is ``"all"`` (every valid pose), ``"spread"`` (every second elevation and azimuth:
    36 starts on a 12x12 grid) or a number K of seeded random valid starts per instance.
    ``chunk`` is part of the protocol because stochastic agents draw from one generator in
    chunk order, so a different chunking would draw different random moves.
    """

    starts: str | int = "all"
    greedy: bool = True
    seed: int = 0
    chunk: int = 4096

    def __post_init__(self) -> None:
        check_starts(self.starts)
        if self.chunk < 1:
            raise LarError(f"the evaluation chunk must hold at least one episode, not {self.chunk}")

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def check_starts(starts: str | int) -> str | int:
    """``starts`` if it names a start set (see :class:`Protocol`), else a one-line error."""
    if isinstance(starts, str) and starts not in START_SETS:
        raise LarError(f"--starts must be 'all', 'spread' or a number, not '{starts}'")
    if isinstance(starts, int) and starts < 1:
        raise LarError(f"--starts needs at least 1 start per instance, not {starts}")
    return starts


def parse_starts(text: str) -> str | int:
    """The ``--starts`` option: 'all', 'spread' or a positive integer, checked as it is read so
    that ``lar reproduce`` fails before it trains anything rather than when it evaluates."""
    try:
        starts: str | int = int(text)
    except ValueError:
        starts = text
    return check_starts(starts)


def episodes(env: ViewGridEnv, protocol: Protocol, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Every (instance, start pose) pair the protocol scores, as (E,) and (E, 2) long tensors.

    Fixed start sets drop the pairs whose start view does not exist for that instance; random
    starts are drawn among the valid views only, so no episode begins on a missing view.
    """
    n = env.n_instances
    if isinstance(protocol.starts, int):
        instances = torch.arange(n, device=env.device).repeat_interleave(protocol.starts)
        return instances, env.random_starts(instances, generator)
    if protocol.starts == "all":
        poses = torch.cartesian_prod(
            torch.arange(env.n_elev, device=env.device), torch.arange(env.n_azim, device=env.device)
        ).reshape(-1, 2)
    else:
        poses = env.spread_starts(SPREAD_STRIDE)
    instances = torch.arange(n, device=env.device).repeat_interleave(len(poses))
    starts = poses.repeat(n, 1)
    if env.valid is not None:
        keep = env.valid[instances, starts[:, 0], starts[:, 1]]
        instances, starts = instances[keep], starts[keep]
    return instances, starts


def _check_rollout(
    log_probs: torch.Tensor,
    poses: torch.Tensor,
    batch: int,
    T: int,
    env: ViewGridEnv,
    instances: torch.Tensor,
    starts: torch.Tensor,
    name: str,
) -> None:
    """Hold an agent to the contract, so a buggy method fails loudly instead of scoring wrongly."""
    if tuple(log_probs.shape) != (batch, T, env.n_classes) or tuple(poses.shape) != (batch, T, 2):
        raise LarError(
            f"method '{name}' broke the rollout contract: log_probs {tuple(log_probs.shape)} and poses"
            f" {tuple(poses.shape)}, expected ({batch}, {T}, {env.n_classes}) and ({batch}, {T}, 2)"
        )
    _check_poses(poses, env, instances, starts, name)


def _check_poses(
    poses: torch.Tensor, env: ViewGridEnv, instances: torch.Tensor, starts: torch.Tensor, name: str
) -> None:
    """The episodes began at their starts and visited only views that exist."""
    if not torch.equal(poses[:, 0], starts):
        raise LarError(f"method '{name}' did not begin its episodes at the given start poses")
    if env.valid is not None:
        seen = env.valid[instances[:, None], poses[..., 0], poses[..., 1]]
        if not bool(seen.all()):
            raise LarError(f"method '{name}' visited {int((~seen).sum())} views that do not exist")


def protocol_chunks(
    env: ViewGridEnv, protocol: Protocol, name: str, quiet: bool, split: str = "test"
) -> Iterator[tuple[torch.Tensor, torch.Tensor, torch.Generator]]:
    """The protocol's episodes in chunks: (instances, starts, the generator of the agent's draws),
    with a progress bar (``split``: which split ``env`` holds, for the error of an empty one)."""
    generator = torch.Generator(device=env.device).manual_seed(protocol.seed)
    instances, starts = episodes(env, protocol, generator)
    if len(instances) == 0:
        raise LarError(f"the {split} split has no episodes to evaluate (no instances or no valid start)")
    bounds = range(0, len(instances), protocol.chunk)
    for lo in progress(bounds, total=len(bounds), desc=f"eval {name}", quiet=quiet):
        yield instances[lo : lo + protocol.chunk], starts[lo : lo + protocol.chunk], generator


@torch.no_grad()
def error_per_step(
    agent: Any,
    env: ViewGridEnv,
    T: int,
    protocol: Protocol,
    name: str = "agent",
    quiet: bool = False,
    split: str = "test",
) -> tuple[list[float], int]:
    """The look-around task's mean completion error x 1000 after each step 1..T (lower is better),
    over the protocol's episodes, and the episode count (``agent``: a look-around agent, see
    ``lar_cli.methods.look_around.CompletionAgent``)."""
    total, count = torch.zeros(T, dtype=torch.float64, device=env.device), 0
    for inst, st, generator in protocol_chunks(env, protocol, name, quiet, split):
        out = agent.complete(env, inst, st, T, greedy=protocol.greedy, generator=generator)
        if tuple(out.errors.shape) != (len(inst), T) or tuple(out.poses.shape) != (len(inst), T, 2):
            raise LarError(f"method '{name}' broke the completion contract: errors {tuple(out.errors.shape)}")
        _check_poses(out.poses, env, inst, st, name)
        total += out.errors.double().sum(dim=0)
        count += len(inst)
    return (total / count).tolist(), count


@torch.no_grad()
def accuracy_per_step(
    agent: Agent,
    env: ViewGridEnv,
    T: int,
    protocol: Protocol,
    name: str = "agent",
    quiet: bool = False,
    split: str = "test",
) -> tuple[list[float], int]:
    """Percent of episodes whose arg-max label is right after each step 1..T, and the episode count."""
    correct, count = torch.zeros(T, dtype=torch.long, device=env.device), 0
    for inst, st, generator in protocol_chunks(env, protocol, name, quiet, split):
        out = agent.rollout(env, inst, st, T, greedy=protocol.greedy, generator=generator)
        _check_rollout(out.log_probs, out.poses, len(inst), T, env, inst, st, name)
        correct += (out.log_probs.argmax(dim=-1) == env.labels[inst][:, None]).sum(dim=0)
        count += len(inst)
    return (correct.double() * 100.0 / count).tolist(), count
