"""The space a study searches: the ranges a method's config declares beside its fields
(``option(space=...)`` in :mod:`lar_cli.training.configs`), narrowed, replaced or fixed by a
``--space`` file."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from lar_cli.core.errors import LarError, file_error
from lar_cli.core.provenance import read_json
from lar_cli.training.configs import Config, parse_value, user_key
from lar_cli.training.space import Choice, IntUniform, LogUniform, Range, Uniform

SPACE_SECTIONS = ("search", "fixed", "declared")
RANGE_KINDS = {"log": LogUniform, "uniform": Uniform, "int": IntUniform, "choice": Choice}


@dataclass(frozen=True)
class SearchSpace:
    """What a study searches (user key -> range) and what it fixes (user key -> value)."""

    ranges: dict[str, Range]
    fixed: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"search": {k: r.describe() for k, r in self.ranges.items()}, "fixed": self.fixed}


def declared_space(config_class: type[Config]) -> dict[str, Range]:
    """The ranges a method's config declares beside its fields, in field order."""
    return {user_key(f): f.metadata["space"] for f in fields(config_class) if f.metadata.get("space")}


def _field_types(defaults: Config) -> dict[str, type]:
    """User key -> the Python type of that option."""
    return {user_key(f): type(getattr(defaults, f.name)) for f in fields(defaults)}


def _parse_range(key: str, spec: Any, declared: Range | None, kind: type, where: str) -> Range:
    """One ``search`` entry: ``[low, high]`` (the declared kind, else by the option's type),
    ``{"log"|"uniform"|"int": [low, high]}`` or ``{"choice": [values...]}``."""
    if isinstance(spec, dict) and len(spec) == 1 and next(iter(spec)) in RANGE_KINDS:
        name, ends = next(iter(spec.items()))
    elif isinstance(spec, list):
        name = next(
            (n for n, cls in RANGE_KINDS.items() if isinstance(declared, cls) and n != "choice"),
            "int" if kind is int else "uniform" if kind is float else "choice",
        )
        ends = spec
    else:
        raise LarError(
            f'{where}: {key}: expected [low, high], {{"log": [low, high]}}, {{"uniform": ...}},'
            f' {{"int": ...}} or {{"choice": [values]}}, not {json.dumps(spec)}'
        )
    if not isinstance(ends, list) or not ends:
        raise LarError(f"{where}: {key}: the range is empty")
    if name == "choice":
        return Choice(tuple(ends))
    if len(ends) != 2 or not all(isinstance(e, (int, float)) and not isinstance(e, bool) for e in ends):
        raise LarError(f"{where}: {key}: a {name} range is two numbers [low, high], not {json.dumps(ends)}")
    low, high = ends
    if not (math.isfinite(low) and math.isfinite(high)) or low > high:
        raise LarError(f"{where}: {key}: the range {low:g}..{high:g} is empty")
    if name == "log" and low <= 0:
        raise LarError(f"{where}: {key}: a log range must be above 0, not from {low:g}")
    if name == "int" or kind is int:
        if kind is not int or not (float(low).is_integer() and float(high).is_integer()):
            raise LarError(
                f"{where}: {key}: {'an integer range needs integer ends' if kind is int else f'is a {kind.__name__} option, not an integer'}"
            )
        return IntUniform(int(low), int(high))
    return RANGE_KINDS[name](float(low), float(high))


def check_range(defaults: Config, key: str, rng: Range, where: str) -> None:
    """Every end (or choice) of ``rng`` must be a valid value of the option ``key``."""
    for value in rng.ends():
        defaults.with_values({key: value}, f"{where}: {key} range")


def build_space(defaults: Config, spec: Mapping[str, Any] | None = None, where: str = "--space") -> SearchSpace:
    """The declared space of ``defaults``'s config, with a ``--space`` file's edits applied.

    ``spec`` holds up to three sections: ``search`` (key -> range, replacing the declared
    one), ``fixed`` (key -> value, not searched) and ``declared`` (false: search only the
    ``search`` keys). Keys the method does not have are refused with the valid ones listed.
    """
    spec = dict(spec or {})
    unknown = [k for k in spec if k not in SPACE_SECTIONS]
    if unknown:
        raise LarError(f"{where}: unknown section {', '.join(map(repr, unknown))} (valid: {', '.join(SPACE_SECTIONS)})")
    search, fixed, keep = spec.get("search", {}), spec.get("fixed", {}), spec.get("declared", True)
    if not isinstance(search, dict) or not isinstance(fixed, dict) or not isinstance(keep, bool):
        raise LarError(f"{where}: 'search' and 'fixed' must be JSON objects and 'declared' true or false")
    declared = declared_space(type(defaults))
    valid = defaults.keys()
    bad = [k for k in [*search, *fixed] if k not in valid]
    if bad:
        listing = ", ".join(sorted(valid)) if valid else "none: this method has no options"
        raise LarError(
            f"{where}: unknown key{'s' if len(bad) > 1 else ''} {', '.join(map(repr, bad))} (valid keys: {listing})"
        )
    both = sorted(set(search) & set(fixed))
    if both:
        raise LarError(f"{where}: {', '.join(both)} both searched and fixed")
    types = _field_types(defaults)
    ranges = {k: r for k, r in declared.items() if keep and k not in fixed}
    for key, item in search.items():
        ranges[key] = _parse_range(key, item, declared.get(key), types[key], where)
    for key, rng in ranges.items():
        check_range(defaults, key, rng, where)
    defaults.with_values(fixed, f"{where}: fixed")
    if not ranges:
        raise LarError(
            f"{where}: nothing left to search"
            if declared
            else "this method has no hyper-parameters to search (declare a space or give --space)"
        )
    return SearchSpace(ranges, {k: parse_value(v, types[k]) for k, v in fixed.items()})


def read_space_file(path: str | Path, defaults: Config) -> SearchSpace:
    """:func:`build_space` from a JSON ``--space`` file; errors name the file."""
    path = Path(path)
    spec = read_json(path)
    if not isinstance(spec, dict):
        raise file_error(path, "must hold a JSON object (sections search, fixed, declared)")
    return build_space(defaults, spec, str(path))
