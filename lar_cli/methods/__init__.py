"""The methods of Table 1, one small module each, looked up by name."""

from __future__ import annotations

from lar_cli.methods.base import Agent, Group, Method, Rollout
from lar_cli.methods.registry import config_families, get_method, method_names, register

# Importing the modules registers them; the order here is the order of the table's rows.
# isort: off
from lar_cli.methods import chance  # noqa: E402, F401
from lar_cli.methods import single_view  # noqa: E402, F401
from lar_cli.methods import random_average  # noqa: E402, F401
from lar_cli.methods import random_recurrent  # noqa: E402, F401
from lar_cli.methods import large_moves  # noqa: E402, F401
from lar_cli.methods import best_open_loop  # noqa: E402, F401
from lar_cli.methods import prior  # noqa: E402, F401
from lar_cli.methods import active_rnn  # noqa: E402, F401
from lar_cli.methods import lookahead_active_rnn  # noqa: E402, F401
from lar_cli.methods import lookahead_active_rnn_average  # noqa: E402, F401
from lar_cli.methods import transferred_look_around  # noqa: E402, F401
from lar_cli.methods import look_around  # noqa: E402, F401
# isort: on

from lar_cli.methods import oracle_moves  # noqa: E402, F401

__all__ = ["Agent", "Group", "Method", "Rollout", "config_families", "get_method", "method_names", "register"]
