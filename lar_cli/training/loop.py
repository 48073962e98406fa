"""The epoch loop every neural method shares: batches, the hybrid loss, SGD, early stopping.

A run is resumable at epoch granularity: after every epoch the loop appends the epoch's
metrics, then saves ``last.pt`` with the weights, the optimizer's momentum buffers, the
early-stopping counters and both random number generators. A resumed run therefore replays
exactly the epochs an uninterrupted run would have.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, cast

import torch

from lar_cli.core.errors import LarError
from lar_cli.core.progress import progress, status
from lar_cli.core.runs import RunDir
from lar_cli.data.statistics import view_statistics
from lar_cli.env import ViewGridEnv
from lar_cli.models import ActiveRecognizer, ModelSpec, answer
from lar_cli.training.configs import (
    ActorConfig,
    LookaheadConfig,
    MemoryConfig,
    NeuralConfig,
    PolicyConfig,
    TransferConfig,
)
from lar_cli.training.context import TrainContext
from lar_cli.training.objective import hybrid_loss
from lar_cli.training.open_loop import choose_open_loop, searches_after
from lar_cli.training.teacher import recognition_score, teacher_moves
from lar_cli.training.transfer import load_guide, start_from_look_around

EVAL_BATCH = 2048  # episodes per forward pass when measuring accuracy (bounded memory)


class NonFiniteLoss(LarError):
    """Training diverged: a step's loss is NaN or infinite, so every later step would be too.

    Raised before the step is taken, so the last checkpoint (the previous epoch) stays sound."""

    def __init__(self, loss: float, batch: int):
        super().__init__(
            f"the training loss is {loss} at step {batch} of the epoch: training stopped (the run keeps its"
            " last finished epoch); check the data file's features, or start again with a smaller lr"
            " (--overwrite --set lr=...)"
        )


@dataclass(frozen=True)
class Recipe:
    """What distinguishes one method on the shared network from another; fixed by the method,
    not by --set.

    ``config`` is the method's options, and its family says which parts the network has: a
    MemoryConfig a recurrent AGGREGATOR (without one, the pose-agnostic single-view net), an
    ActorConfig an ACTOR whose moves REINFORCE learns, a LookaheadConfig a LOOKAHEAD module and
    its loss. So the options a method offers and the parts it trains are one declaration.
    """

    config: type[NeuralConfig]
    # The moves of a network without an ACTOR (None: the ACTOR's): a content-blind walk
    # (lar_cli.models.walks) "random", "large-moves" or "open-loop" (a table chosen on
    # validation), or "transferred" (a frozen look-around policy's)
    moves: str | None = None
    readout: str = "step"  # how the agent reads per-step outputs (see lar_cli.models.answer)

    def __post_init__(self) -> None:
        if (self.moves is None) != issubclass(self.config, ActorConfig):
            raise ValueError(
                f"Recipe({self.config.__name__}, moves={self.moves!r}): a config with an actor's options"
                " learns its moves, one without names them"
            )

    @property
    def policy(self) -> str:
        """ "learned" (the ACTOR), or the walk the moves follow."""
        return self.moves or "learned"

    @property
    def memory(self) -> bool:
        return issubclass(self.config, MemoryConfig)

    @property
    def lookahead(self) -> bool:
        return issubclass(self.config, LookaheadConfig)


def build_spec(
    recipe: Recipe, config: NeuralConfig, env: ViewGridEnv, T: int, guide: dict[str, Any] | None = None
) -> ModelSpec:
    """The architecture of ``recipe`` with hyper-parameters ``config`` on ``env``'s data
    (``guide``: the spec of the look-around model a transferred policy follows).

    A config without a family's options has no such part: no memory (the single-view net), or
    no actor (random moves; the spec's own actor defaults are then never used).
    """
    memory = config if isinstance(config, MemoryConfig) else None
    actor = config if isinstance(config, ActorConfig) else None
    return ModelSpec(
        feature_dim=env.feature_dim,
        n_moves=env.n_moves,
        n_classes=env.n_classes,
        proprio_dim=env.proprio_dim if actor and actor.proprio else 0,
        n_steps=T if recipe.memory else 1,
        hidden=config.hidden,
        motion_dim=config.motion_dim if recipe.memory else 0,
        cell=memory.cell if memory else "none",
        dropout=config.dropout,
        view_dropout=config.view_dropout,
        policy=recipe.policy,
        actor_head=actor.actor_head if actor else ModelSpec.actor_head,
        actor_norm=actor.actor_norm if actor else ModelSpec.actor_norm,
        lookahead=recipe.lookahead,
        open_loop_bins=env.n_proprio_values if recipe.policy == "open-loop" else 0,
        guide=guide,
    )


def starts_per_instance(n_instances: int, most: int, budget: int) -> int:
    """Validation starts per instance: ``most``, or fewer (at least one) to stay near ``budget``.

    Early stopping compares epochs on these episodes. Past a few thousand of them, more starts
    of the same scenes hardly sharpen that comparison (the scenes, not the starts, are the
    sample), while validation cost a third of a SUN360-scale epoch at 16 starts of ~900 scenes.
    """
    return max(1, min(most, budget // max(n_instances, 1)))


def fixed_episodes(env: ViewGridEnv, per_instance: int, seed: int, device: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Validation episodes drawn once per run, so epochs are compared on the same episodes."""
    generator = torch.Generator(device).manual_seed(seed + 7919)
    instances = torch.arange(env.n_instances, device=device).repeat(per_instance)
    return instances, env.random_starts(instances, generator)


def episode_accuracy(
    model: ActiveRecognizer,
    env: ViewGridEnv,
    instances: torch.Tensor,
    starts: torch.Tensor,
    T: int,
    readout: str,
    seed: int,
) -> tuple[list[float], list[int]]:
    """Greedy accuracy after every step over the given episodes, and the moves' histogram."""
    generator = torch.Generator(env.device).manual_seed(seed)
    correct = torch.zeros(T, device=env.device)
    hist = torch.zeros(env.n_moves, dtype=torch.long)
    for lo in range(0, len(instances), EVAL_BATCH):
        idx, pose = instances[lo : lo + EVAL_BATCH], starts[lo : lo + EVAL_BATCH]
        log_probs, _, moves = answer(model, env, idx, pose, T, True, generator, readout)
        correct += (log_probs.argmax(dim=2) == env.labels[idx][:, None]).float().sum(dim=0)
        hist += torch.bincount(moves.reshape(-1).cpu(), minlength=env.n_moves)
    return (correct / max(len(instances), 1)).tolist(), hist.tolist()


def epoch_order(n_instances: int, min_episodes: int, generator: torch.Generator, device: str) -> torch.Tensor:
    """The training instances of one epoch: shuffled passes until at least ``min_episodes``.

    A small dataset (a few hundred scenes) would otherwise give an epoch of a handful of SGD
    steps, too few between two validations; every pass draws fresh start poses anyway.
    """
    passes = max(1, -(-min_episodes // max(n_instances, 1)))
    return torch.cat([torch.randperm(n_instances, generator=generator, device=device) for _ in range(passes)])


def training_batches(
    env: ViewGridEnv, config: NeuralConfig, generator: torch.Generator
) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    """One epoch's batches of training episodes: (instances, fresh random starts) of
    :func:`epoch_order`, ``batch_size`` at a time (a last batch of one is dropped: BatchNorm
    cannot normalise it)."""
    order = epoch_order(env.n_instances, config.min_epoch_episodes, generator, str(env.device))
    for lo in range(0, len(order), config.batch_size):
        instances = order[lo : lo + config.batch_size]
        if len(instances) >= 2:
            yield instances, env.random_starts(instances, generator)


def sgd_step(
    optimizer: torch.optim.Optimizer, total: torch.Tensor, actor: list[torch.Tensor], clip: float | None, step: int
) -> float:
    """One SGD step on ``total`` (the actor's gradient norm clipped at ``clip``); its value.

    A loss that is not finite is refused before the step, so the weights stay sound."""
    loss = float(total.detach())
    if not math.isfinite(loss):
        raise NonFiniteLoss(loss, step)
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    if actor and clip is not None:
        torch.nn.utils.clip_grad_norm_(actor, clip)
    optimizer.step()
    return loss


def train_epoch(
    model: ActiveRecognizer,
    optimizer: torch.optim.Optimizer,
    env: ViewGridEnv,
    config: NeuralConfig,
    T: int,
    majority: int,
    generator: torch.Generator,
) -> dict[str, Any]:
    """One epoch over the training instances (see :func:`epoch_order`), fresh random starts."""
    model.train()
    sums = {"loss": 0.0, "softmax": 0.0, "reinforce": 0.0, "lookahead": 0.0, "teacher": 0.0, "reward": 0.0}
    correct = torch.zeros(T, device=env.device)
    entropy = torch.zeros(max(T - 1, 0), device=env.device)
    moves = torch.zeros(env.n_moves, dtype=torch.long, device=env.device)
    actor = list(model.actor.parameters()) if model.actor is not None else []
    clip = config.policy_clip if isinstance(config, PolicyConfig) else None  # only a learned policy has an actor
    teaching = isinstance(config, PolicyConfig) and config.teacher > 0 and T > 1
    n_batches = 0
    for instances, starts in training_batches(env, config, generator):
        traj = model.rollout(env, instances, starts, T, greedy=False, generator=generator)
        labels = env.labels[instances]
        taught = None
        if teaching:
            judge = recognition_score(model, labels)
            taught = teacher_moves(model, env, instances, traj, judge, config.teacher_candidates, generator)
        losses = hybrid_loss(model, traj, labels, majority, config, teacher_moves=taught)
        loss = sgd_step(optimizer, losses.total, actor, clip, n_batches + 1)
        n_batches += 1
        sums["loss"] += loss
        for key in ("softmax", "reinforce", "lookahead", "teacher", "reward"):
            sums[key] += getattr(losses, key)
        correct += losses.correct.float().mean(dim=0)
        if traj.entropy is not None:
            entropy += traj.entropy.detach().mean(dim=0)
        moves += torch.bincount(traj.moves.reshape(-1), minlength=env.n_moves)
    n = max(n_batches, 1)
    record: dict[str, Any] = {key: value / n for key, value in sums.items()}
    record["train_acc"] = (correct / n).tolist()
    if actor:
        record["policy_entropy"] = (entropy / n).tolist()
    record["move_hist"] = moves.tolist()
    return record


def _checkpoint(
    model: ActiveRecognizer,
    optimizer: torch.optim.Optimizer,
    state: dict[str, Any],
    generator: torch.Generator,
) -> dict[str, Any]:
    """Everything a resumed run needs to replay the next epoch exactly."""
    return {
        "model": model.state_dict(),
        "spec": model.spec.to_dict(),
        "optimizer": optimizer.state_dict(),
        "state": dict(state),
        "torch_rng": torch.get_rng_state(),
        "generator_rng": generator.get_state(),
    }


def _restore(
    run: RunDir,
    model: ActiveRecognizer,
    optimizer: torch.optim.Optimizer,
    generator: torch.Generator,
    device: str,
) -> dict[str, Any]:
    """Load ``last.pt`` into the model, optimizer and RNGs if there is one; return the counters."""
    if not run.has_checkpoint("last"):
        return {"epoch": 0, "best_val": -math.inf, "best_epoch": -1, "bad_epochs": 0}
    checkpoint = run.load_checkpoint("last", device)
    model.load_state_dict(checkpoint["model"])
    optimizer.load_state_dict(checkpoint["optimizer"])
    torch.set_rng_state(checkpoint["torch_rng"])
    generator.set_state(checkpoint["generator_rng"])
    return dict(checkpoint["state"])


def load_model(run: RunDir, name: str = "best", device: str = "cpu") -> ActiveRecognizer:
    """Rebuild a trained model from a checkpoint of ``run`` (loaded with weights_only)."""
    checkpoint = run.load_checkpoint(name, device)
    model = ActiveRecognizer(ModelSpec(**checkpoint["spec"])).to(device)
    model.load_state_dict(checkpoint["model"])
    return model.eval()


def make_optimizer(model: ActiveRecognizer, config: NeuralConfig) -> torch.optim.Optimizer:
    """SGD with momentum (or Adam) and weight decay, created once per run (its state is checkpointed).

    The actor gets its own parameter group when ``actor_lr`` scales its learning rate (see
    ActorConfig). ``fused``: one kernel over all parameters, where ``foreach`` falls back to
    one op per parameter tensor on CPU (the timings: benchmarks/README_train.md).
    """
    scale = config.actor_lr if isinstance(config, ActorConfig) else 1.0
    if model.actor is None or scale == 1.0:
        groups: list[dict[str, Any]] = [{"params": model.trainable_parameters()}]
    else:
        actor = {id(p) for p in model.actor.parameters()}
        groups = [
            {"params": [p for p in model.trainable_parameters() if id(p) not in actor]},
            {"params": list(model.actor.parameters()), "lr": config.lr * scale},
        ]
    if config.optimizer == "adam":
        return torch.optim.Adam(groups, lr=config.lr, weight_decay=config.weight_decay, fused=True)
    return torch.optim.SGD(
        groups,
        lr=config.lr,
        momentum=config.momentum,
        weight_decay=config.weight_decay,
        fused=True,
    )


def epoch_line(record: dict[str, Any], state: dict[str, Any], max_epochs: int, score: Score) -> str:
    """One epoch as a line of the log: its loss, its validation score, the best so far."""
    return (
        f"epoch {record['epoch']}/{max_epochs}: loss {record['loss']:.4f}, {score.describe(record)}"
        f" (best {score.shown(state['best_val'])} at epoch {state['best_epoch']}), {record['seconds']:.1f} s"
    )


@dataclass(frozen=True)
class Score:
    """How epochs are compared for early stopping: the record's ``key`` at the last step,
    higher is better (accuracy) or lower (completion error); the state keeps it as a higher-is-
    better number."""

    key: str
    name: str
    higher_is_better: bool = True

    def of(self, record: dict[str, Any]) -> float:
        value = float(record[self.key][-1])
        return value if self.higher_is_better else -value

    def shown(self, value: float) -> str:
        return f"{value if self.higher_is_better else -value:.3f}"

    def describe(self, record: dict[str, Any]) -> str:
        return f"{self.name} {self.shown(self.of(record))}"


ACCURACY = Score("val_acc", "val accuracy")


def run_epochs(
    context: TrainContext,
    model: ActiveRecognizer,
    optimizer: torch.optim.Optimizer,
    generator: torch.Generator,
    state: dict[str, Any],
    train_one: Callable[[], dict[str, Any]],
    validate: Callable[[dict[str, Any], int], None],
    score: Score = ACCURACY,
) -> None:
    """The epoch loop every neural method shares, resumable at every epoch from ``state``
    (:func:`resume`): ``train_one`` trains an epoch and returns its record, ``validate(record,
    epoch)`` adds the validation metrics that ``score`` compares; the best epoch's weights are
    ``best.pt``, and training stops after ``patience`` epochs without a better one."""
    config = cast(NeuralConfig, context.config)
    run = context.run
    epochs = range(int(state["epoch"]), config.max_epochs)
    for epoch in progress(epochs, total=len(epochs), desc="train", quiet=context.quiet, lines=False):
        if state["bad_epochs"] >= config.patience:
            break
        began = time.perf_counter()
        try:
            record = train_one()
        except NonFiniteLoss as exc:
            raise LarError(f"epoch {epoch + 1}: {exc}") from None
        validate(record, epoch)
        record["epoch"] = epoch + 1
        record["seconds"] = time.perf_counter() - began
        state["epoch"] = epoch + 1
        if score.of(record) > state["best_val"]:
            state.update(best_val=score.of(record), best_epoch=epoch + 1, bad_epochs=0)
            run.save_checkpoint("best", {"model": model.state_dict(), "spec": model.spec.to_dict(), "epoch": epoch + 1})
        else:
            state["bad_epochs"] += 1
        run.append_metrics(record)
        run.save_checkpoint("last", _checkpoint(model, optimizer, state, generator))
        status(epoch_line(record, state, config.max_epochs, score), context.quiet)
        if context.on_epoch is not None:
            context.on_epoch(record)


def resume(
    context: TrainContext, model: ActiveRecognizer, optimizer: torch.optim.Optimizer, generator: torch.Generator
) -> dict[str, Any]:
    """The weights, optimizer and generators of the run's last checkpoint, if any, and its
    counters; the metrics logged after that checkpoint are dropped."""
    state = _restore(context.run, model, optimizer, generator, context.device)
    context.run.truncate_metrics(int(state["epoch"]))
    return state


def start(context: TrainContext) -> torch.Generator:
    """Threads and seeds of a run, before its model is made: the run's random draws come from
    torch's global generator (initialisation, dropout) and the returned one (episodes)."""
    config = cast(NeuralConfig, context.config)
    if config.threads > 0:
        torch.set_num_threads(config.threads)
    torch.manual_seed(context.seed)
    return torch.Generator(context.device).manual_seed(context.seed)


def validation_episodes(context: TrainContext, val_env: ViewGridEnv) -> tuple[torch.Tensor, torch.Tensor]:
    """The run's fixed validation episodes (see :func:`starts_per_instance`)."""
    config = cast(NeuralConfig, context.config)
    per_instance = starts_per_instance(val_env.n_instances, config.val_starts, config.val_episodes)
    return fixed_episodes(val_env, per_instance, context.seed, context.device)


def fit(context: TrainContext, recipe: Recipe) -> None:
    """Train a neural method into ``context.run``, continuing from its last checkpoint if any."""
    config = cast(NeuralConfig, context.config)  # the driver built it from the method's config_class
    run, device, T = context.run, context.device, context.T
    generator = start(context)
    env = ViewGridEnv(context.train, context.meta, device=device)
    val_env = ViewGridEnv(context.val, context.meta, device=device)
    guide = load_guide(config.policy_from, context.data_sha256) if isinstance(config, TransferConfig) else None
    frozen = guide is not None and recipe.policy == "transferred"  # else fine-tuned from it
    model = ActiveRecognizer(build_spec(recipe, config, env, T, guide["spec"] if frozen else None)).to(device)
    optimizer = make_optimizer(model, config)
    if not run.has_checkpoint("last"):  # a resumed run restores them
        if config.standardise:
            model.sensor.set_standardisation(*view_statistics(context.train))
        if frozen:
            model.guide.load_state_dict(guide["model"])
        elif guide is not None:
            start_from_look_around(model, guide, config.policy_from)
    state = resume(context, model, optimizer, generator)
    majority = int(torch.bincount(env.labels, minlength=env.n_classes).argmax())
    val_instances, val_starts = validation_episodes(context, val_env)

    def validate(record: dict[str, Any], epoch: int) -> None:
        if recipe.policy == "open-loop" and searches_after(epoch + 1):  # the next epochs train on it
            record["open_loop"] = choose_open_loop(model, val_env, val_instances, val_starts, T).tolist()
        record["val_acc"], record["val_move_hist"] = episode_accuracy(
            model, val_env, val_instances, val_starts, T, recipe.readout, context.seed
        )

    run_epochs(
        context,
        model,
        optimizer,
        generator,
        state,
        lambda: train_epoch(model, optimizer, env, config, T, majority, generator),
        validate,
    )
