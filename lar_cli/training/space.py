"""Search ranges of hyper-parameters, declared beside each config field (``option(space=...)``).

A range only says where ``lar tune`` may look; the field's own bound or choices still say what
is valid. Ranges draw through an Optuna trial's ``suggest_*`` methods, but this module does not
import Optuna: a config is usable (and ``lar train`` fast to start) without it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol


class Suggests(Protocol):
    """The part of ``optuna.Trial`` a range needs."""

    def suggest_float(self, name: str, low: float, high: float, *, log: bool = False) -> float: ...

    def suggest_int(self, name: str, low: int, high: int) -> int: ...

    def suggest_categorical(self, name: str, choices: Any) -> Any: ...


@dataclass(frozen=True)
class Range:
    """Where to look for one option's value."""

    def draw(self, trial: Suggests, key: str) -> Any:
        raise NotImplementedError

    def ends(self) -> tuple[Any, ...]:
        """The values whose validity makes the whole range valid (endpoints, or every choice)."""
        raise NotImplementedError

    def describe(self) -> str:
        raise NotImplementedError


@dataclass(frozen=True)
class LogUniform(Range):
    """A positive number drawn uniformly on a log scale: learning rates, decays, strengths."""

    low: float
    high: float

    def draw(self, trial: Suggests, key: str) -> float:
        return trial.suggest_float(key, self.low, self.high, log=True)

    def ends(self) -> tuple[Any, ...]:
        return (self.low, self.high)

    def describe(self) -> str:
        return f"log-uniform {self.low:g}..{self.high:g}"


@dataclass(frozen=True)
class Uniform(Range):
    """A number drawn uniformly: dropout rates, loss weights."""

    low: float
    high: float

    def draw(self, trial: Suggests, key: str) -> float:
        return trial.suggest_float(key, self.low, self.high)

    def ends(self) -> tuple[Any, ...]:
        return (self.low, self.high)

    def describe(self) -> str:
        return f"uniform {self.low:g}..{self.high:g}"


@dataclass(frozen=True)
class IntUniform(Range):
    """An integer drawn uniformly from low..high, both included."""

    low: int
    high: int

    def draw(self, trial: Suggests, key: str) -> int:
        return trial.suggest_int(key, self.low, self.high)

    def ends(self) -> tuple[Any, ...]:
        return (self.low, self.high)

    def describe(self) -> str:
        return f"integer {self.low}..{self.high}"


@dataclass(frozen=True)
class Choice(Range):
    """One of a few values: cells, heads, baselines, switches, batch sizes."""

    values: tuple[Any, ...]

    def draw(self, trial: Suggests, key: str) -> Any:
        return trial.suggest_categorical(key, list(self.values))

    def ends(self) -> tuple[Any, ...]:
        return self.values

    def describe(self) -> str:
        return "one of " + ", ".join(str(v).lower() if isinstance(v, bool) else str(v) for v in self.values)
