"""Every method's hyper-parameters: one typed, documented, validated dataclass per method family.

A field is declared with :func:`option`: its default, a one-line meaning, and the range or the
choices its value must be in. The meaning is what ``lar train --list-options`` prints and what
the options tables of docs/training.md and docs/prior.md are generated from
(:func:`refresh_tables`, run by ``lar docs refresh``; a test keeps them equal), so code, help and docs cannot drift apart.
``__post_init__`` parses every value by its field's type (a ``--set`` text or a JSON value may
be given as is) and raises one :class:`LarError` naming every bad value at once.

Neural defaults follow the paper and the group's later public code (SGD momentum 0.9, weight
decay 5e-3, hidden 256, lambda 1.5, policy gradient-norm clip 10), with the epoch budget chosen
so that a run on the small built-in benchmark takes seconds. One departure, a compute budget
chosen on validation: steps of 128 episodes at lr 1.4e-2 (theirs: 32 at 7e-3; a step of 32 is
bound by its number of ops, not its FLOPs, so 4x the episodes cost about 2x the time) and a
patience of 6 epochs (12 before) reached the same validation accuracy in about 0.4x the
training time (docs/training.md, "The step size"). ``--set batch_size=32 --set lr=0.007 --set
patience=12`` trains the paper's way. GERMS-like data (one degree of freedom, few instances)
gets the "more aggressive regularisation" the paper says it needed (:meth:`Config.for_kind`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping
from dataclasses import Field, dataclass, field, fields, replace
from typing import Any, ClassVar, TypeVar, get_type_hints

from lar_cli.core.errors import LarError, did_you_mean
from lar_cli.data.viewgrid import ViewGridMeta
from lar_cli.models.parts import ACTOR_HEADS, CELLS
from lar_cli.training.space import Choice, LogUniform, Range, Uniform

KINDS = ("sun360", "germs")
OPTIMIZERS = ("sgd", "adam")
BASELINES = ("majority", "batch")  # of recognition's 0/1 reward (lar_cli.training.objective)
LOOK_AROUND_BASELINES = ("batch", "critic")
COMPLETION_TARGETS = ("auto", "features", "pixels")
TRUE_WORDS = ("true", "1", "yes", "on")
FALSE_WORDS = ("false", "0", "no", "off")


def dataset_kind(meta: ViewGridMeta) -> str:
    """ "germs" for a one-axis grid (a turntable), "sun360" for a two-axis one.

    A file may say so itself with ``extra["kind"]``; otherwise the grid's shape decides.
    """
    kind = meta.extra.get("kind")
    if kind in KINDS:
        return str(kind)
    return "germs" if 1 in meta.grid.shape else "sun360"


# ------------------------------------------------------------------------------ declaring options


@dataclass(frozen=True)
class Bound:
    """A range a numeric option must be in: ``text`` is how errors and docs say it."""

    text: str
    holds: Callable[[float], bool]
    reason: str = ""  # why, when the bound is not obvious


POSITIVE = Bound("> 0", lambda v: v > 0)
NON_NEGATIVE = Bound(">= 0", lambda v: v >= 0)
PROBABILITY = Bound("in [0, 1)", lambda v: 0 <= v < 1)
BATCH = Bound(">= 2", lambda v: v >= 2, "BatchNorm needs at least 2 episodes per batch")


def option(
    default: Any,
    help: str,
    *,
    bound: Bound | None = None,
    choices: tuple[str, ...] = (),
    key: str | None = None,
    space: Range | None = None,
    needs: str | None = None,
) -> Any:
    """A config field: ``key`` is the user-facing name when the field's own cannot be it;
    ``space`` is where ``lar tune`` searches for it (no space: it keeps its value); ``needs``
    the field that must be set (non-zero, non-empty) for this one to change anything."""
    metadata = {"help": help, "bound": bound, "choices": choices, "key": key, "space": space, "needs": needs}
    return field(default=default, metadata=metadata)


def user_key(f: Field) -> str:
    """The name of a field in --set, --config files, config.json and the docs."""
    return f.metadata.get("key") or f.name


def parse_value(value: Any, wanted: type) -> Any:
    """``value`` (a --set text or a JSON value) as the type ``wanted`` (bool, int, float or
    str); ValueError says what was expected.

    Bools accept true/false, 1/0, yes/no, on/off; an int refuses a fraction; numbers must be finite.
    """
    if wanted is bool:
        if isinstance(value, bool):
            return value
        word = value.strip().lower() if isinstance(value, str) else None
        if word in TRUE_WORDS or word in FALSE_WORDS:
            return word in TRUE_WORDS
        raise ValueError("expected true or false")
    if wanted in (int, float):
        if isinstance(value, bool) or not isinstance(value, (int, float, str)):
            raise ValueError(f"expected {'an integer' if wanted is int else 'a number'}")
        try:
            number = float(value)
        except ValueError:
            raise ValueError(f"expected {'an integer' if wanted is int else 'a number'}") from None
        if not math.isfinite(number):
            raise ValueError("expected a finite number")
        if wanted is int:
            if not number.is_integer():
                raise ValueError("expected an integer")
            return int(value) if isinstance(value, int) else int(number)
        return number
    if wanted is str:
        if not isinstance(value, str):
            raise ValueError("expected a string")
        return value.strip()
    raise TypeError(f"options of type {wanted} are not supported")


def _problem(f: Field, value: Any) -> str | None:
    """Why a parsed value is out of its field's range or choices, or None."""
    choices, bound = f.metadata.get("choices"), f.metadata.get("bound")
    if choices and value not in choices:
        return f"choose from {', '.join(choices)}"
    if bound is not None and not bound.holds(value):
        return f"must be {bound.text}" + (f"; {bound.reason}" if bound.reason else "")
    return None


C = TypeVar("C", bound="Config")


@dataclass(frozen=True)
class Config:
    """Hyper-parameters of a method. This class itself is the config of a method without options."""

    # per dataset kind, the fields whose default differs from the class's own
    PER_KIND: ClassVar[dict[str, dict[str, Any]]] = {}

    def __post_init__(self) -> None:
        hints, bad = get_type_hints(type(self)), []
        for f in fields(self):
            raw = getattr(self, f.name)
            try:
                value = parse_value(raw, hints[f.name])
            except ValueError as exc:
                bad.append(f"{user_key(f)}={raw!r} ({exc})")
                continue
            object.__setattr__(self, f.name, value)
            problem = _problem(f, value)
            if problem:
                bad.append(f"{user_key(f)}={value!r} ({problem})")
        if bad:
            raise LarError(f"bad option {', '.join(bad)}")

    @classmethod
    def for_kind(cls: type[C], kind: str) -> C:
        """The defaults for a dataset kind ("sun360", "germs")."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in cls.PER_KIND.get(kind, {}).items() if k in names})

    @classmethod
    def keys(cls) -> list[str]:
        return [user_key(f) for f in fields(cls)]

    def with_values(self: C, values: Mapping[str, Any], where: str) -> C:
        """This config with options replaced (user key -> text or JSON value); errors begin with ``where``."""
        names = {user_key(f): f.name for f in fields(self)}
        unknown = [key for key in values if key not in names]
        if unknown:
            valid = f"valid keys: {', '.join(sorted(names))}" if names else "this method has no options"
            plural = "s" if len(unknown) > 1 else ""
            hint = did_you_mean(unknown[0], names) if len(unknown) == 1 else ""
            raise LarError(f"{where}: unknown config key{plural} {', '.join(map(repr, unknown))}{hint} ({valid})")
        try:
            return replace(self, **{names[key]: value for key, value in values.items()})
        except LarError as exc:
            raise LarError(f"{where}: {exc}") from None

    def to_dict(self) -> dict[str, Any]:
        """The plain JSON dict stored as a run's ``hparams`` (user keys)."""
        return {user_key(f): getattr(self, f.name) for f in fields(self)}


# ------------------------------------------------------------------------------------- families


@dataclass(frozen=True)
class NeuralConfig(Config):
    """Every neural method: the sensor, SGD, early stopping, threads."""

    PER_KIND = {"sun360": {}, "germs": {"dropout": 0.5, "view_dropout": 0.2}}

    hidden: int = option(256, "width of s_t and a_t", bound=POSITIVE)
    motion_dim: int = option(
        16, "width of the sensor's motion pipeline (the single-view net has none)", bound=NON_NEGATIVE
    )
    dropout: float = option(0.0, "dropout after the sensor's merge layer", bound=PROBABILITY, space=Uniform(0.0, 0.6))
    view_dropout: float = option(0.0, "dropout on the input feature vector", bound=PROBABILITY, space=Uniform(0.0, 0.5))
    optimizer: str = option(
        "sgd",
        "sgd (with momentum: the paper's) or adam (the look-around papers'); its state survives --resume",
        choices=OPTIMIZERS,
    )
    lr: float = option(1.4e-2, "learning rate", bound=NON_NEGATIVE, space=LogUniform(1e-3, 5e-2))
    momentum: float = option(0.9, "SGD momentum (adam: unused)", bound=NON_NEGATIVE)
    weight_decay: float = option(5e-3, "L2 weight decay", bound=NON_NEGATIVE, space=LogUniform(1e-5, 1e-2))
    batch_size: int = option(128, "episodes per SGD step", bound=BATCH, space=Choice((32, 64, 128)))
    max_epochs: int = option(60, "at most this many epochs", bound=POSITIVE)
    min_epoch_episodes: int = option(
        2048, "an epoch repeats shuffled passes (fresh starts each) until it has this many episodes", bound=POSITIVE
    )
    standardise: bool = option(True, "standardise views with the training split's per-dimension mean and std")
    patience: int = option(
        6, "stop after this many epochs without a better validation accuracy at step T", bound=NON_NEGATIVE
    )
    val_starts: int = option(
        16, "random start poses per validation instance, drawn once per run (at most: see val_episodes)", bound=POSITIVE
    )
    val_episodes: int = option(
        4096,
        "a large validation split gets fewer starts per instance (at least one), about this many episodes in all",
        bound=POSITIVE,
    )
    threads: int = option(1, "torch intra-op threads (0: torch's default)", bound=NON_NEGATIVE)


@dataclass(frozen=True)
class MemoryConfig(NeuralConfig):
    """Neural methods with a recurrent memory (an AGGREGATOR over the views so far)."""

    cell: str = option(
        "rnn",
        "recurrent cell: rnn (the paper's a_t = ReLU(s_t + W a_{t-1})) or lstm",
        choices=tuple(c for c in CELLS if c != "none"),
        space=Choice(("rnn", "lstm")),
    )


@dataclass(frozen=True)
class ActorConfig(MemoryConfig):
    """Neural methods with a learned policy (ACTOR trained by REINFORCE), whatever their task."""

    # actor_head, actor_norm, PolicyConfig.baseline and LookaheadConfig.detach_target stay options
    # but lar tune does not search them: validation rejected what they change (docs/tune.md)
    actor_head: str = option(
        "softmax",
        "the actor's output: softmax, or clamp (the paper figure's clamp + L1 normalisation)",
        choices=ACTOR_HEADS,
    )
    actor_norm: bool = option(False, "LayerNorm on the actor's input (false: the paper's plain linear actor)")
    actor_lr: float = option(
        1.0,
        "the actor's learning rate as a multiple of lr (1: the paper's single rate)",
        bound=POSITIVE,
        space=LogUniform(0.01, 1.0),
    )
    proprio: bool = option(True, "append proprioception (elevation / arm position) to ACTOR's and LOOKAHEAD's input")
    policy_clip: float = option(10.0, "gradient-norm clip on the actor's weights", bound=POSITIVE)
    reward_scale: float = option(
        1.0, "multiplies the REINFORCE reward (recognition: correct(y_T) - baseline; look-around: error removed)"
    )
    entropy: float = option(
        0.0,
        "weight of the policy-entropy bonus subtracted from the loss (0: the paper's objective)",
        bound=NON_NEGATIVE,
        space=Uniform(0.0, 0.3),
    )
    teacher: float = option(
        0.0,
        "weight of the one-step teacher: the actor's cross-entropy toward the move whose next view "
        "helps most (recognition: the true class's log-odds; look-around: the completion's error); 0: "
        "the paper's objective; 3 was best on validation of benchmark v2; an epoch takes several times as "
        "long (benchmarks/teacher_cost.py)",
        bound=NON_NEGATIVE,
        space=Uniform(0.0, 5.0),
    )
    teacher_candidates: int = option(
        0,
        "moves the teacher scores at each choice: the policy's likeliest half and the rest at random "
        "(0: every move); its cost grows with the number",
        bound=NON_NEGATIVE,
        needs="teacher",
    )


@dataclass(frozen=True)
class PolicyConfig(ActorConfig):
    """Recognition with a learned policy: the baseline of its 0/1 reward, and the teacher's 12
    candidate moves: the fewest of 4, 8, 12 and 16 whose validation accuracy at T was within one
    standard error of the every-move teacher's on both built-in sets (docs/training.md, "A
    one-step teacher"), at about a third of its cost."""

    teacher_candidates: int = option(
        12,
        "moves the teacher scores at each choice: the policy's likeliest half and the rest at random "
        "(0: every move); its cost grows with the number",
        bound=NON_NEGATIVE,
        needs="teacher",
    )

    baseline: str = option(
        "majority",
        "REINFORCE baseline: majority (the paper's) or batch (leave-one-out batch mean)",
        choices=BASELINES,
    )


@dataclass(frozen=True)
class TransferConfig(MemoryConfig):
    """Recognition whose moves come from a trained look-around policy (lar_cli.training.transfer)."""

    policy_from: str = option("", "the look-around run whose policy is transferred (lar train --policy-from RUN)")


@dataclass(frozen=True)
class FineTuneConfig(PolicyConfig, TransferConfig):
    """Recognition whose SENSOR, AGGREGATOR and ACTOR start as a look-around run's and are
    fine-tuned by the recognition objective (the active RNN's options, and ``policy_from``)."""


@dataclass(frozen=True)
class CompletionConfig(MemoryConfig):
    """The look-around task (lar_cli.training.completion): what each view's target is, and the
    optimiser the papers used (Adam), whose rate and decay were chosen on validation of both
    built-in sets (docs/lookaround.md, "Choices"): SGD's reached a worse validation error on the
    SUN360-like set in 4x the epochs."""

    optimizer: str = option(
        "adam",
        "sgd (with momentum: the paper's) or adam (the look-around papers')",
        choices=OPTIMIZERS,
    )
    lr: float = option(3e-3, "learning rate", bound=NON_NEGATIVE, space=LogUniform(3e-4, 1e-2))
    weight_decay: float = option(0.0, "L2 weight decay", bound=NON_NEGATIVE, space=LogUniform(1e-6, 1e-3))
    target: str = option(
        "features",
        "what is completed of each view: features, pixels (its thumbnail in [0, 1], the papers' target;"
        " a decoder of V x h x w x C outputs), or auto (pixels where the data file stores thumbnails)",
        choices=COMPLETION_TARGETS,
    )
    decoder_width: int = option(
        512,
        "width of the DECODER's hidden layer (its output layer, width x views x target size, is most of its cost)",
        bound=POSITIVE,
    )
    decoded_views: int = option(
        0,
        "views of the grid a training batch decodes and scores, drawn afresh each batch (the loss and the"
        " reward are then unbiased estimates of the whole grid's); 0: every view. Validation and evaluation"
        " always score every view",
        bound=NON_NEGATIVE,
    )
    target_dim: int = option(
        32,
        "features: size of each view's completion target, its standardised features' leading principal components",
        bound=POSITIVE,
    )


@dataclass(frozen=True)
class LookAroundConfig(CompletionConfig, ActorConfig):
    """The look-around task with a learned policy: the baseline of its REINFORCE reward, and a
        longer patience. On validation of both built-in sets (docs/lookaround.md, "Choices") the
        error plateaus for some 20 epochs while the policy is still undecided, then falls by 50 on
        the SUN360-like set once it commits to its moves; a patience of 6 stopped runs inside the
        plateau (a GERMS-like seed at epoch 8, a SUN360-like one at 14 on another CPU). Its teacher
    (the demo sidekick) scores every move: fewer candidates were measured for recognition only."""

    patience: int = option(
        20, "stop after this many epochs without a better validation error at step T", bound=NON_NEGATIVE
    )

    baseline: str = option(
        "batch",
        "REINFORCE baseline: batch (the papers' average reward, leave-one-out) or critic (a learned "
        "value of each choice, regressed on the error it removed)",
        choices=LOOK_AROUND_BASELINES,
        space=Choice(LOOK_AROUND_BASELINES),
    )
    sidekick_from: str = option(
        "",
        "a finished look-around-one-view run on the same file: the reward sidekick that scores each "
        "training view by how well it alone completes its scene ('': none)",
    )
    sidekick: float = option(
        1.0,
        "weight of the sidekick's bonus for a new view (with sidekick_from)",
        bound=NON_NEGATIVE,
        needs="sidekick_from",
    )
    sidekick_epochs: int = option(
        10, "the sidekick's weight falls linearly to 0 over these epochs", bound=POSITIVE, needs="sidekick_from"
    )


@dataclass(frozen=True)
class LookaheadConfig(PolicyConfig):
    """The look-ahead method: a LOOKAHEAD module and its forecast loss.

    ``lam`` is the user's ``lambda`` (a Python keyword): the explicit key keeps every existing
    run's config.json, every --config file and the paper's name valid.
    """

    lam: float = option(
        1.5,
        "weight of the look-ahead loss on SENSOR and AGGREGATOR",
        bound=NON_NEGATIVE,
        key="lambda",
        space=Uniform(0.0, 3.0),
    )
    detach_target: bool = option(True, "stop-gradient on the forecast's target a_{t+1}")


@dataclass(frozen=True)
class PriorConfig(Config):
    """The prior per-pose methods (Transinformation, SeqDP): classifier bank and Monte Carlo."""

    lr: float = option(
        1e-3, "Adam learning rate of the per-pose classifiers", bound=POSITIVE, space=LogUniform(1e-4, 1e-2)
    )
    l2: float = option(
        1e-3,
        "L2 strength on each pose's weights (0.5 · l2 · ‖W_pose‖² in its loss)",
        bound=NON_NEGATIVE,
        space=LogUniform(1e-5, 1e-1),
    )
    epochs: int = option(30, "at most this many epochs", bound=POSITIVE)
    patience: int = option(
        5, "stop when no pose's validation log-loss improved for this many epochs", bound=NON_NEGATIVE
    )
    batch_size: int = option(128, "training instances (each with all its poses) per step", bound=POSITIVE)
    mc_samples: int = option(32, "Monte Carlo draws per episode and step", bound=POSITIVE, space=Choice((16, 32, 64)))
    mc_pool_per_class: int = option(
        100, "training instances per class kept for the draws (<= 0: all)", space=Choice((50, 100, 200))
    )
    mc_chunk: int = option(256, "episodes per batched information-gain evaluation (bounds memory)", bound=POSITIVE)


# --------------------------------------------------------------------------------- describing them


def _type_text(f: Field, wanted: type) -> str:
    if f.metadata.get("choices"):
        return " or ".join(f.metadata["choices"])
    bound = f.metadata.get("bound")
    return f"{wanted.__name__} {bound.text}" if bound else wanted.__name__


def _value_text(value: Any) -> str:
    """A value as ``--set`` takes it back: true/false, a float in its shortest exact form (3, 0.014)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        short = f"{value:g}"
        return short if float(short) == value else repr(value)
    return str(value)


def _rows(cls: type[Config], own_only: bool) -> list[tuple[Field, str]]:
    """(field, type text) of ``cls``'s fields; with ``own_only``, only those it adds to its base
    or declares anew (another default)."""
    hints = get_type_hints(cls)
    inherited = (
        {
            f.name: f.default
            for base in reversed(cls.__mro__[1:])
            if hasattr(base, "__dataclass_fields__")
            for f in fields(base)
        }
        if own_only
        else {}
    )
    return [
        (f, _type_text(f, hints[f.name]))
        for f in fields(cls)
        if f.name not in inherited or inherited[f.name] != f.default
    ]


# Options that tell no variant of a method from another: how many threads trained a run (not what
# it learned), and the run a transferred policy comes from (every such run names one, a
# different one each seed).
NOT_VARIANTS = frozenset({"threads", "policy_from"})
# Options naming another run that a method may go without: whether one is named tells a variant
# (a look-around run with a reward sidekick), which run (one per seed) does not.
RUN_NAMES = frozenset({"sidekick_from"})


def variant_text(cls: type[Config], kind: str, hparams: Mapping[str, Any]) -> str:
    """The options of a run's ``hparams`` that differ from ``cls``'s defaults for its dataset
    ``kind``, as ``key=value, key=value`` (sorted by key, values as ``--set`` takes them), "" for
    none: what tells the table row of a variant (``--set teacher=3``) from the default's. Keys
    ``cls`` does not know (an older run's) are ignored; a key an older run lacks counts as its
    default. Leaves out :data:`NOT_VARIANTS`, and an option whose ``needs`` is unset (the
    teacher's candidates without a teacher change nothing); an option of :data:`RUN_NAMES` that
    is set reads ``key=RUN``."""
    defaults = cls.for_kind(kind).to_dict()
    needs = {user_key(f): f.metadata.get("needs") for f in fields(cls)}
    changed = {
        key: value
        for key, value in hparams.items()
        if key in defaults
        and key not in NOT_VARIANTS
        and value != defaults[key]
        and (needs[key] is None or hparams.get(needs[key], defaults[needs[key]]))
    }
    return ", ".join(
        f"{key}={'RUN' if key in RUN_NAMES else _value_text(value)}" for key, value in sorted(changed.items())
    )


def adds_options(cls: type[Config]) -> bool:
    """Whether ``cls`` adds options to its bases (or declares one anew): whether it has a table."""
    return bool(_rows(cls, own_only=True))


def options_table(cls: type[Config]) -> str:
    """The markdown table of the options ``cls`` adds to its base: key, type, default, meaning."""
    lines = ["| key | type | default | meaning |", "| --- | --- | --- | --- |"]
    for f, type_text in _rows(cls, own_only=True):
        default = _value_text(f.default)
        per_kind = [f"{kind}: {_value_text(v[f.name])}" for kind, v in cls.PER_KIND.items() if f.name in v]
        if per_kind:
            default += f" ({', '.join(per_kind)})"
        lines.append(f"| `{user_key(f)}` | {type_text} | {default} | {f.metadata['help']} |")
    return "\n".join(lines)


def options_text(config: Config) -> str:
    """Plain-text columns of every option of ``config``: key, type, value, meaning."""
    rows = [
        (user_key(f), type_text, _value_text(getattr(config, f.name)), f.metadata["help"])
        for f, type_text in _rows(type(config), own_only=False)
    ]
    widths = [max(len(row[i]) for row in rows) for i in range(3)]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(row, widths)) + "  " + row[3] for row in rows)


_MARKER = re.compile(r"^<!-- options: (\w+) -->\n\n(?:\|.*\n)*", re.M)


def refresh_tables(markdown: str, families: Mapping[str, type[Config]]) -> str:
    """``markdown`` with the table after each ``<!-- options: FamilyName -->`` line regenerated
    from ``families[FamilyName]`` (the methods' families: lar_cli.methods.config_families)."""
    return _MARKER.sub(lambda m: f"<!-- options: {m.group(1)} -->\n\n{options_table(families[m.group(1)])}\n", markdown)
