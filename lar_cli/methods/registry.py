"""The registry of methods, apart from the package's ``__init__`` (which imports every method
module, in table order): a method module registers its class here with :func:`register` and
never imports its package, so there is no import cycle. Commands look a method up by name with
:func:`get_method`."""

from __future__ import annotations

from lar_cli.core.errors import LarError, did_you_mean
from lar_cli.methods.base import Method
from lar_cli.training.configs import Config, adds_options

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


def config_families() -> dict[str, type[Config]]:
    """By name, every config class the registered methods' options are made of that adds options
    of its own: what an ``<!-- options: Name -->`` marker of the docs names (lar docs refresh
    writes its table), so a method's own config class needs no list of families to join."""
    classes = (cls for method in _REGISTRY.values() for cls in method.config_class.__mro__)
    return {cls.__name__: cls for cls in classes if issubclass(cls, Config) and adds_options(cls)}
