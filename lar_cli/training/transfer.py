"""Transfer to recognition: a recogniser that looks where a look-around policy looks.

Jayaraman & Grauman (CVPR 2018, section 3.4) and Ramakrishnan, Jayaraman & Grauman (Science
Robotics 2019) reuse a policy trained to complete the view grid, with no label, for recognition:
the look-around model chooses the views and a recogniser names the scene. Here the look-around
run's whole model is the recogniser's GUIDE (:class:`lar_cli.models.recognizer.GuideWalk`): it is
copied into the recognition model, frozen, and its greedy moves drive the episodes on which the
recogniser's sensor, aggregator and classifiers are trained and evaluated, so the policy is
bit for bit the look-around run's. Fine-tuned, the recognition model starts as the look-around
model (its SENSOR, AGGREGATOR and ACTOR: :func:`start_from_look_around`) and the recognition
objective trains all of it, the policy included.
"""

from __future__ import annotations

from typing import Any

from torch import nn

from lar_cli.core.errors import LarError, file_error
from lar_cli.core.runs import RunDir

GUIDES = ("look-around",)  # the methods whose runs hold a look-around policy to transfer
SHARED_PARTS = ("sensor", "aggregator", "actor")  # what a fine-tuned recogniser starts from


def load_guide(policy_from: str, data_sha256: str) -> dict[str, Any]:
    """The best checkpoint of the finished look-around run ``policy_from`` (its ``spec`` and
    ``model``), checked to be a learned look-around policy trained on the same data file."""
    if not policy_from:
        raise LarError("a transferred policy needs its look-around run: --policy-from RUN")
    return source_run(policy_from, GUIDES, "--policy-from", data_sha256).load_checkpoint("best")


def source_run(path: str, methods: tuple[str, ...], option: str, data_sha256: str) -> RunDir:
    """The run ``path`` that ``option`` names for a run to build on, checked to be a finished run
    of one of ``methods`` trained on the same data file (the scenes it knows are the new run's)."""
    run = RunDir(path)
    if not run.config_path.is_file():
        raise LarError(f"{path}: not a run directory ({option} takes a {' or '.join(methods)} run)")
    config = run.read_config()
    if config.get("method") not in methods:
        raise file_error(run.path, f"is a '{config.get('method')}' run; {option} takes a {' or '.join(methods)} run")
    if not run.is_finished():
        raise file_error(run.path, "run is not finished (train it to the end, or resume it, first)")
    if config.get("data_sha256") != data_sha256:
        raise file_error(run.path, "was trained on another data file (sha256 differs): it knows other scenes")
    return run


def start_from_look_around(model: nn.Module, guide: dict[str, Any], policy_from: str) -> None:
    """Copy the look-around checkpoint ``guide``'s SENSOR, AGGREGATOR and ACTOR into ``model``."""
    for part in SHARED_PARTS:
        prefix = f"{part}."
        weights = {key[len(prefix) :]: value for key, value in guide["model"].items() if key.startswith(prefix)}
        try:
            getattr(model, part).load_state_dict(weights)
        except (AttributeError, RuntimeError):
            raise file_error(
                policy_from,
                f"its {part} does not fit this run's: train both with the same hidden, motion_dim, cell and proprio",
            ) from None
