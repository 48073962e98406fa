"""The registry of methods, apart from the package's ``__init__`` (which imports every method
module, in table order): a method module registers its class here with :func:`register` and
never imports its package, so there is no import cycle. Commands look a method up by name with
:func:`get_method`."""

from __future__ import annotations

from lar_cli.core.errors import LarError, did_you_mean
from lar_cli.methods.base import Method

_REGISTRY: dict[str, type[Method]] = {}


def register(cls: type[Method]) -> type[Method]:
    """Class decorator: make a method available to ``lar train --method NAME``."""
    if cls.name in _REGISTRY:
        raise ValueError(f"method '{cls.name}' registered twice")
    _REGISTRY[cls.name] = cls
    return cls


def method_names() -> list[str]:
    """Every registered method, in registration (table) order."""
    return list(_REGISTRY)


def get_method(name: str) -> Method:
    """An instance of the named method (``active_rnn`` and ``Active-RNN`` name ``active-rnn``),
    or a one-line error with the closest name and the ones that exist."""
    key = name.strip().lower().replace("_", "-")
    if key not in _REGISTRY:
        raise LarError(
            f"unknown method '{name}'{did_you_mean(key, _REGISTRY)} (choose from: {', '.join(method_names())})"
        )
    return _REGISTRY[key]()
