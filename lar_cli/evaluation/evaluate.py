"""Evaluating finished runs on their test split, with results cached in the run directory.

A result is cached as ``RUN_DIR/eval.json`` (the run's own method) or ``RUN_DIR/eval-NAME.json``
(a readout method NAME that reads this run's model differently). The cache is keyed by the
protocol, the sha256 of the checkpoint and of the data file the run was trained on, so a
retrained run or a changed protocol is evaluated afresh, while rerunning a table costs nothing.

Two options score a run otherwise, each cached beside the default result (:func:`cache_path`):
``split="val"`` (``--split val``) the file's validation instances by the same protocol, opening
the file for that split alone, so the test split is never read; ``moves="random"`` (``--moves
random``) the run's own recogniser shown seeded random moves in place of its policy (the control
that tells whether a policy reads its views), a row labelled "... (random moves)". Every record
says which (``split``: "test" or "val"; ``moves``: "policy" or "random").

A run records the path of its data file; ``data=FILE`` (``--data``) follows a file that has
moved since, accepted only when its sha256 is the recorded one, so a run is never scored on
other data than it was trained on.

Every record names the options its run was trained with where they differ from its method's
defaults (``options``, :func:`run_options`), so that a variant (``lar train --set teacher=3``)
is a row of its own, labelled "Active RNN (teacher=3)". They are read from the run's
``config.json`` each time, cached result or not: a finished run's config never changes (a
resumed run must keep its options), so the cache key need not hold them, and results cached
before records held them are labelled right.
"""

from __future__ import annotations

import functools
import json
import os
import time
from collections.abc import Iterable, Sequence
from concurrent import futures
from pathlib import Path
from typing import Any

import torch

from lar_cli import __version__
from lar_cli.core.devices import resolve_device
from lar_cli.core.errors import LarError, file_error
from lar_cli.core.processes import job_threads, worker_pool
from lar_cli.core.progress import note, progress
from lar_cli.core.provenance import sha256_file, sha256_file_cached, utc_now, write_json_atomic
from lar_cli.core.runs import RunDir
from lar_cli.data.viewgrid import SplitData, ViewGridMeta, open_viewgrid
from lar_cli.env import ViewGridEnv
from lar_cli.evaluation.protocol import Protocol, accuracy_per_step, error_per_step
from lar_cli.evaluation.tables import row_label
from lar_cli.methods import Method, get_method, method_names
from lar_cli.methods.look_around import CompletionAgent, LookAroundMethod
from lar_cli.methods.neural import NeuralMethod
from lar_cli.models.walks import random_walk
from lar_cli.training.configs import variant_text

EVAL_FORMAT = 1  # bump when the meaning of a cached result changes
REQUIRED_CONFIG = ("method", "data", "data_sha256", "dataset", "seed", "T")
EVAL_SPLITS = ("test", "val")  # what --split scores (the training split never: runs learned it)
MOVES = ("policy", "random")  # --moves: the run's own policy, or seeded random moves


@functools.lru_cache(maxsize=1)
def _load_split(path: str, size: int, mtime_ns: int, split: str) -> tuple[ViewGridMeta, SplitData]:
    grid = open_viewgrid(path, splits=(split,))  # only this split is opened, checked and read
    return grid.meta, grid.load_split(split)


def check_split(split: str) -> str:
    """``split`` if evaluation scores it (:data:`EVAL_SPLITS`), else a one-line error."""
    if split not in EVAL_SPLITS:
        raise LarError(f"evaluation scores the test or the val split, not '{split}'")
    return split


def check_moves(moves: str) -> str:
    """``moves`` if it is one of :data:`MOVES`, else a one-line error."""
    if moves not in MOVES:
        raise LarError(f"moves must be 'policy' or 'random', not '{moves}'")
    return moves


def load_split(path: Path, split: str = "test") -> tuple[ViewGridMeta, SplitData]:
    """A split of a data file (the file opened for it alone), kept in memory while consecutive
    runs share the file."""
    stat = path.stat()
    return _load_split(str(path), stat.st_size, stat.st_mtime_ns, check_split(split))


def load_test(path: Path) -> tuple[ViewGridMeta, SplitData]:
    """The test split of a data file, kept in memory while consecutive runs share the file."""
    return load_split(path, "test")


def shows_random_moves(method: Method) -> bool:
    """Whether ``method``'s agent can be shown random moves in place of its own (``--moves
    random``): the neural rows and the look-around rows, whose recogniser (sensor, aggregator,
    classifiers or decoder) takes its moves from a walk. Chance reads no view, the prior
    active methods' belief is their move rule's own, and a row that is its moves (the oracle's,
    ``row_is_its_moves``) would be its run's row again; they have no such row."""
    return isinstance(method, (NeuralMethod, LookAroundMethod)) and not method.row_is_its_moves


def with_random_moves(agent: Any, method: Method) -> Any:
    """``agent`` (of ``method``) walking uniformly random allowed moves, drawn from the
    evaluation's generator: the rule of the random rows (:func:`lar_cli.models.walks.random_walk`),
    so a run whose method already moves at random scores exactly as it does without."""
    if not shows_random_moves(method) or not hasattr(agent, "policy"):
        raise LarError(f"method '{method.name}' has no recogniser that can be shown random moves (--moves random)")
    agent.policy = random_walk
    return agent


def checkpoint_fingerprint(run: RunDir) -> str:
    """sha256 of what evaluation loads: ``best.pt``, else every checkpoint, else finished.json."""
    if run.has_checkpoint("best"):
        return sha256_file(run.checkpoint_path("best"))
    files = sorted(run.path.glob("*.pt")) or [run.finished_path]
    return "+".join(sha256_file(f) for f in files)


def run_config(run: RunDir) -> dict[str, Any]:
    """The config of a finished run, with the keys evaluation relies on checked."""
    config = run.read_config()
    missing = [k for k in REQUIRED_CONFIG if k not in config]
    if missing:
        raise file_error(run.config_path, f"missing key(s) {', '.join(missing)}")
    if not run.is_finished():
        raise file_error(run.path, "run is not finished (train it to the end, or resume it, first)")
    return config


def readouts_of(method: str, meta: ViewGridMeta | None = None) -> list[str]:
    """Registered readout methods that read a trained run of ``method`` (table order); with
    ``meta``, only those that apply to data like it (the oracle row needs recorded scenes)."""
    return [
        name
        for name in method_names()
        if get_method(name).readout_of == method and (meta is None or get_method(name).applies_to(meta))
    ]


def cache_path(run: RunDir, method: str, config: dict[str, Any], split: str = "test", moves: str = "policy") -> Path:
    """``eval.json`` (the run's own method) or ``eval-NAME.json`` (a readout NAME); a result on
    the validation split or with random moves adds ``.val`` and ``.random-moves`` before
    ``.json`` (``eval.val.random-moves.json``), so each is cached beside the default one."""
    stem = "eval" if method == config["method"] else f"eval-{method}"
    stem += (".val" if split == "val" else "") + (".random-moves" if moves == "random" else "")
    return run.path / f"{stem}.json"


def _cache_key(
    config: dict[str, Any],
    method: str,
    protocol: Protocol,
    fingerprint: str,
    split: str = "test",
    moves: str = "policy",
) -> dict[str, Any]:
    key = {
        "eval_format": EVAL_FORMAT,
        "method": method,
        "protocol": protocol.as_dict(),
        "checkpoint_sha256": fingerprint,
        "data_sha256": config["data_sha256"],
        "T": int(config["T"]),
    }
    # only where not the default: caches of the test split and the policy's moves stay valid
    if split != "test":
        key["split"] = split
    if moves != "policy":
        key["moves"] = moves
    return key


def _read_cache(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None  # absent or damaged: evaluate again and overwrite


def run_data_path(run: RunDir, config: dict[str, Any], data: str | Path | None = None) -> Path:
    """The run's data file, checked to be the very file it was trained on: ``data`` where given
    (the file moved since), else the path the run recorded."""
    if data is not None:
        data = given_data(data)
        if sha256_file_cached(data) != config["data_sha256"]:
            raise file_error(data, f"sha256 differs from that of the data file run {run.path} was trained on")
        return data
    path = Path(config["data"])
    if not path.is_file():
        raise file_error(
            path, f"data file of run {run.path} not found (moved or deleted?); give its place with --data FILE"
        )
    if sha256_file_cached(path) != config["data_sha256"]:
        raise file_error(path, f"changed since run {run.path} was trained (sha256 differs); retrain the run")
    return path


def given_data(data: str | Path) -> Path:
    """A data file given in place of the recorded one, checked to exist (one line, not a traceback)."""
    data = Path(data)
    if not data.is_file():
        raise file_error(data, "no such data file (given with --data)")
    return data


def data_for_runs(runs: Sequence[tuple[RunDir, dict[str, Any]]], data: str | Path | None) -> list[Path | None]:
    """Per (run, config), the data file ``data`` stands in for (None: its recorded one). One FILE
    given to several runs stands in where a run's recorded file is missing (then FILE must have
    its sha256: one line naming the run, before anything is evaluated) or has FILE's sha256; a
    FILE that is none of the runs' data is refused rather than silently ignored."""
    if data is None:
        return [None] * len(runs)
    data = given_data(data)
    digest = sha256_file_cached(data)
    chosen = [
        run_data_path(run, config, data)
        if not Path(config["data"]).is_file() or config["data_sha256"] == digest
        else None
        for run, config in runs
    ]
    if not any(chosen):
        raise file_error(
            data, "is the data file of none of the runs (sha256 differs) and theirs are in place; leave out --data"
        )
    return chosen


def run_options(config: dict[str, Any]) -> str:
    """The options a run (its ``config.json``) was trained with where they differ from its
    method's defaults for its dataset kind, ``teacher=3, teacher_candidates=8`` ("" for none):
    :func:`~lar_cli.training.configs.variant_text`."""
    method = get_method(config["method"])
    return variant_text(method.config_class, config.get("kind", ""), config.get("hparams", {}))


def method_reading(run: RunDir, config: dict[str, Any], method: str | None) -> Method:
    """The method to read ``run`` as: its own (None), or a readout of its method; else one line."""
    reader = get_method(method or config["method"])
    name = reader.name
    if name != config["method"] and reader.readout_of != config["method"]:
        raise LarError(f"method '{name}' cannot read run {run.path} (a '{config['method']}' run)")
    return reader


def check_applies(method: Method, data: Path, meta: ViewGridMeta) -> None:
    """One line naming the data file when ``method`` cannot be evaluated on it (Method.applies_to)."""
    if not method.applies_to(meta):
        raise file_error(data, f"lacks {method.requires}, which method '{method.name}' needs")


def evaluate_run(
    run_dir: str | Path,
    steps: Sequence[int] = (2, 3, 5),
    starts: str | int = "all",
    greedy: bool = True,
    method: str | None = None,
    seed: int = 0,
    device: str = "cpu",
    quiet: bool = False,
    data: str | Path | None = None,
    split: str = "test",
    moves: str = "policy",
    variants: bool = True,
) -> dict[str, Any]:
    """Accuracy of a finished run at every step 1..T under the protocol, cached in the run dir.

    ``method`` names the method to evaluate the run as: the run's own (None) or a readout method
    whose ``readout_of`` is the run's method; ``data`` the run's data file where it has moved
    (:func:`run_data_path`). The returned record holds ``per_step`` (percent after each step),
    ``at_steps`` (the requested ``steps`` that are <= T) and the data file's ``data_sha256`` and
    ``data_file`` name, which tables group by: runs of one dataset name on different files
    (other features, other test set) must not be averaged.

    ``split`` is the split scored ("test", or "val": the validation instances by the same
    protocol, the test split never read); ``moves`` "policy" (the method's own moves) or
    "random" (its recogniser shown seeded random moves, :func:`with_random_moves`; refused for
    a method without one, :func:`shows_random_moves`). The record says both (``split``,
    ``moves``), and a random-moves record's ``label`` ends in " (random moves)". It says the
    run's ``options`` too (:func:`run_options`), in its label where there are any; with
    ``variants`` False, "" whatever they are (the run stands for its method).
    """
    check_split(split)
    check_moves(moves)
    run = RunDir(run_dir)
    config = run_config(run)
    evaluated = method_reading(run, config, method)
    name = evaluated.name
    if moves == "random" and not shows_random_moves(evaluated):
        raise LarError(f"method '{name}' has no recogniser that can be shown random moves (--moves random)")
    protocol = Protocol(starts=starts, greedy=greedy, seed=seed)
    key = _cache_key(config, name, protocol, checkpoint_fingerprint(run), split, moves)
    if data is not None:
        data = run_data_path(run, config, data)  # checked even when the cache answers: it names the record's file
    path = cache_path(run, name, config, split, moves)
    record = _read_cache(path)
    if record is None or record.get("key") != key:
        record = _evaluate(run, config, evaluated, protocol, key, device, quiet, data, split, moves)
        write_json_atomic(path, record)
    T = int(config["T"])
    record["at_steps"] = {str(t): record["per_step"][t - 1] for t in steps if 1 <= t <= T}
    record["run"] = str(run.path)
    record["data_sha256"] = key["data_sha256"]  # caches written before records held it have it in their key
    record["data_file"] = Path(data or config["data"]).name
    record["split"], record["moves"] = split, moves  # so do caches written before records held these
    record["options"] = run_options(config) if variants else ""
    record["label"] = row_label(evaluated.label, record["options"], moves)
    return record


def score_per_step(
    method: Method,
    agent: Any,
    env: ViewGridEnv,
    data: Path,
    T: int,
    protocol: Protocol,
    quiet: bool = False,
    split: str = "test",
) -> tuple[list[float], int]:
    """``agent``'s score after each step 1..T on the protocol's episodes of ``env``, read from the
    file ``data``, by its method's task (accuracy in percent, or the look-around task's completion
    error x 1000), and the episode count: what ``lar eval`` records (and the Python API's
    ``evaluate`` returns). A look-around agent reads its targets from ``data`` (a pixel model's
    are the thumbnails of the split scored, wherever the file has moved since training)."""
    if isinstance(agent, CompletionAgent):
        agent.data = data
    score = error_per_step if method.task == "completion" else accuracy_per_step
    return score(agent, env, T, protocol, method.name, quiet, split)


def _evaluate(
    run: RunDir,
    config: dict[str, Any],
    method: Any,
    protocol: Protocol,
    key: dict[str, Any],
    device: str,
    quiet: bool,
    data: str | Path | None,
    split: str = "test",
    moves: str = "policy",
) -> dict[str, Any]:
    began = time.perf_counter()
    path = run_data_path(run, config, data)
    meta, instances = load_split(path, split)
    check_applies(method, path, meta)
    env = ViewGridEnv(instances, meta, device=device)
    agent = method.load_agent(run, device=device)
    if moves == "random":
        agent = with_random_moves(agent, method)
    per_step, n_episodes = score_per_step(method, agent, env, path, int(config["T"]), protocol, quiet, split)
    return {
        "key": key,
        "task": method.task,
        "method": method.name,
        "group": method.group.value,
        "split": split,
        "moves": moves,
        "run_method": config["method"],
        "dataset": config["dataset"],
        "data_sha256": config["data_sha256"],
        "seed": int(config["seed"]),
        "T": int(config["T"]),
        "per_step": per_step,
        "n_episodes": n_episodes,
        "n_instances": len(instances),
        "lar_version": __version__,
        "trained_commit": config.get("lar_commit"),  # None for runs of a wheel or of older lar
        "created": utc_now(),
        "seconds": round(time.perf_counter() - began, 3),
    }


def find_runs(paths: Iterable[str | Path]) -> list[Path]:
    """Run directories given directly, or found below a folder (any folder holding config.json),
    each once however many names lead to it."""
    found: list[Path] = []
    for given in map(Path, paths):
        if (given / "config.json").is_file():
            found.append(given)
            continue
        if not given.exists():
            raise file_error(given, "no such run directory")
        if not given.is_dir():
            raise file_error(given, "not a run directory (a file; give the folder holding config.json)")
        below = runs_below(given)
        if not below:
            raise file_error(given, "not a run directory and holds none (no config.json below it)")
        found.extend(below)
    unique: dict[str, Path] = {}
    for path in found:
        unique.setdefault(os.path.realpath(path), path)
    return list(unique.values())


def runs_below(folder: Path) -> list[Path]:
    """The folders holding config.json below ``folder``, sorted. Symbolic links are followed (a
    study links runs made elsewhere, and skipping them would drop rows from its table without a
    word), each real folder once, so a link back up the tree ends."""
    found, visited = [], set()
    for root, folders, files in os.walk(folder, followlinks=True):
        real = os.path.realpath(root)
        if real in visited:
            folders.clear()
            continue
        visited.add(real)
        if "config.json" in files:
            found.append(Path(root))
    return sorted(found)


def rows_of_run(
    path: Path,
    steps: Sequence[int],
    starts: str | int,
    greedy: bool,
    seed: int,
    device: str,
    threads: int = 0,
    data: Path | None = None,
    split: str = "test",
    moves: str = "policy",
    variants: bool = True,
) -> list[dict[str, Any]]:
    """A run's rows of the table: its own method and each readout of it (``threads``: torch's, in a
    worker; ``data``: its moved data file); with ``moves="random"`` only those of them that can
    be shown random moves (:func:`shows_random_moves`), maybe none; ``variants`` as
    :func:`evaluate_run` says."""
    if threads:
        torch.set_num_threads(threads)
    config = run_config(RunDir(path))
    own, meta = config["method"], load_split(run_data_path(RunDir(path), config, data), split)[0]
    names = [own, *readouts_of(own, meta)]
    if moves == "random":
        names = [name for name in names if shows_random_moves(get_method(name))]
    return [
        evaluate_run(
            path,
            steps,
            starts,
            greedy,
            name,
            seed,
            device,
            quiet=True,
            data=data,
            split=split,
            moves=moves,
            variants=variants,
        )
        for name in names
    ]


def evaluate_runs(
    run_dirs: Iterable[str | Path],
    steps: Sequence[int] = (2, 3, 5),
    starts: str | int = "all",
    greedy: bool = True,
    seed: int = 0,
    device: str = "cpu",
    quiet: bool = False,
    jobs: int = 1,
    data: str | Path | None = None,
    split: str = "test",
    moves: str = "policy",
    variants: bool = True,
) -> list[dict[str, Any]]:
    """Evaluate every run as its own method and as each readout of it: one record per row and run.

    ``jobs`` > 1 evaluates that many runs at a time in worker processes, each writing its run's
    cache; the records come back in the runs' order either way. A SUN360-scale table spends
    most of its evaluation in a few prior-method runs of minutes each, which one process would
    evaluate one after the other. ``data`` is a moved data file, standing in for the recorded
    one of the runs :func:`data_for_runs` says. ``split`` and ``moves`` as :func:`evaluate_run`
    says; with random moves, rows that cannot be shown them are left out (a note names their
    methods) and none at all is a one-line error. ``variants`` True (``lar eval``): runs trained
    with other options than their method's defaults make rows of their own (:func:`run_options`);
    False (``lar reproduce``, whose runs of a method share the one config it chose for them,
    defaults or tuned): a row per method.
    """
    check_split(split)
    check_moves(moves)
    device = resolve_device(device)
    runs = find_runs(run_dirs)
    configs = [run_config(RunDir(path)) for path in runs]
    moved = data_for_runs([(RunDir(path), config) for path, config in zip(runs, configs)], data)
    blind = _blind_to_random_moves(configs) if moves == "random" else []
    args = (steps, starts, greedy, seed, device)
    if jobs <= 1 or len(runs) <= 1:
        rows = [
            rows_of_run(path, *args, data=file, split=split, moves=moves, variants=variants)
            for path, file in progress(zip(runs, moved), total=len(runs), desc="runs", quiet=quiet)
        ]
    else:
        with worker_pool(min(jobs, len(runs))) as pool:
            pending = [
                pool.submit(rows_of_run, path, *args, job_threads(jobs), file, split, moves, variants)
                for path, file in zip(runs, moved)
            ]
            for _ in progress(futures.as_completed(pending), total=len(pending), desc="runs", quiet=quiet):
                pass
        rows = [future.result() for future in pending]
    records = [record for run_rows in rows for record in run_rows]
    if moves == "random" and blind:
        note(f"--moves random leaves out {', '.join(blind)} (no recogniser that can be shown random moves)", quiet)
    return records


def _blind_to_random_moves(configs: Sequence[dict[str, Any]]) -> list[str]:
    """The methods of these runs that have no row with random moves (neither theirs nor a
    readout's); a one-line error, before anything is evaluated, when no run has one."""
    blind = sorted(
        {
            c["method"]
            for c in configs
            if not any(shows_random_moves(get_method(name)) for name in [c["method"], *readouts_of(c["method"])])
        }
    )
    if configs and len(blind) == len({c["method"] for c in configs}):
        raise LarError(
            f"--moves random: none of the runs has a recogniser that can be shown random moves ({', '.join(blind)})"
        )
    return blind
