"""``train_run``: from a view-grid file and a method name to a finished run directory.

The driver owns everything that is the same for every method: validating the data, resolving
the method's typed config (defaults <- --config file <- --set overrides), deciding whether a run
directory may be started, resumed or overwritten, recording provenance, and marking the run
finished.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from contextlib import nullcontext
from pathlib import Path
from typing import Any

from lar_cli import __version__
from lar_cli.core.devices import resolve_device
from lar_cli.core.errors import LarError, file_error
from lar_cli.core.progress import note
from lar_cli.core.provenance import read_json, sha256_file_cached, source_commit, utc_now
from lar_cli.core.runs import RunDir
from lar_cli.core.tensorboard import require_tensorboard
from lar_cli.data.viewgrid import open_viewgrid
from lar_cli.methods import get_method
from lar_cli.training.configs import C, dataset_kind
from lar_cli.training.context import TrainContext

# Training reads only these: the test split is for evaluation, never for fitting or selection.
TRAINING_SPLITS = ("train", "val")

# Keys of config.json that must agree for --resume to continue a run (not "created").
_IDENTITY = ("method", "data_sha256", "seed", "T", "hparams")


def read_config_file(path: Path) -> dict[str, Any]:
    """The key: value pairs of a JSON config file, or of a run's config.json (its "hparams")."""
    loaded = read_json(path)
    loaded = loaded.get("hparams", loaded) if isinstance(loaded, dict) else loaded
    if not isinstance(loaded, dict):
        raise file_error(path, "must hold a JSON object of key: value pairs")
    return loaded


def resolve_config(defaults: C, config_file: str | Path | None, overrides: Sequence[str]) -> C:
    """defaults <- JSON config file <- ``key=value`` overrides, each parsed by its option's type.

    An error names where the bad value came from (the file, or --set) and lists every bad value.
    """
    config = defaults
    if config_file is not None:
        config = config.with_values(read_config_file(Path(config_file)), str(config_file))
    values = {}
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep:
            raise LarError(f"--set {item}: expected key=value")
        values[key.strip()] = text
    return config.with_values(values, "--set") if values else config


def check_T(T: int, grid_shape: tuple[int, int]) -> None:
    """T must be at least 1 and at most the number of grid positions.

    More steps than there are poses cannot show the agent anything new, and on a real grid
    would only mean revisiting views; we treat it as a mistake in the command line.
    """
    positions = grid_shape[0] * grid_shape[1]
    if not 1 <= T <= positions:
        raise LarError(
            f"T={T} is outside 1..{positions} (the {grid_shape[0]}x{grid_shape[1]} grid has {positions} poses)"
        )


def default_out(data_path: Path, method: str, T: int, seed: int) -> Path:
    """Where a run goes without --out: runs/<data file stem>/<method>-T<T>-seed<seed>."""
    return Path("runs") / data_path.stem / f"{method}-T{T}-seed{seed}"


def _prepare_run_dir(run: RunDir, run_config: dict[str, Any], resume: bool, overwrite: bool) -> bool:
    """Decide start / resume / overwrite; return True when the run is already finished.

    Called with the run's writer lock held, so nobody else changes the folder meanwhile."""
    if overwrite and run.contents():
        if not run.config_path.is_file():
            raise file_error(run.path, "exists and is not a lar run directory; not overwriting it")
        run.clear()
    if run.config_path.is_file():
        old = run.read_config()
        if resume:
            changed = [k for k in _IDENTITY if old.get(k) != run_config.get(k)]
            if changed:
                raise file_error(
                    run.path,
                    f"cannot resume: {', '.join(changed)} changed since this run began"
                    " (use --overwrite to start again)",
                )
            return run.is_finished()
        state = "a finished" if run.is_finished() else "an unfinished"
        raise file_error(run.path, f"holds {state} run; pass --resume to continue it or --overwrite to start again")
    if run.contents():
        raise file_error(run.path, "exists and is not empty; choose another --out")
    run.write_config(run_config)
    return False


def _summary(run: RunDir) -> dict[str, Any]:
    metrics = run.read_metrics()
    summary: dict[str, Any] = {"finished": utc_now(), "epochs": len(metrics)}
    if metrics and "val_acc" in metrics[0]:
        best = max(metrics, key=lambda r: r["val_acc"][-1])
        summary.update(best_epoch=best["epoch"], best_val_acc=best["val_acc"])
    if metrics and "val_error" in metrics[0]:  # a look-around run: the lowest completion error
        best = min(metrics, key=lambda r: r["val_error"][-1])
        summary.update(best_epoch=best["epoch"], best_val_error=best["val_error"])
    if metrics and "seconds" in metrics[0]:
        summary["train_seconds"] = sum(r["seconds"] for r in metrics)
    return summary


def train_run(
    data_path: str | Path,
    method: str,
    out: str | Path | None = None,
    seed: int = 0,
    T: int | None = None,
    config_file: str | Path | None = None,
    overrides: Sequence[str] = (),
    resume: bool = False,
    overwrite: bool = False,
    device: str = "cpu",
    quiet: bool = False,
    on_epoch: Callable[[dict[str, Any]], None] | None = None,
    shared_dir: str | Path | None = None,
    wait: bool = False,
    tensorboard: bool = False,
) -> RunDir:
    """Train ``method`` on the view grid ``data_path`` into a run directory and return it.

    ``on_epoch`` hears every epoch's metrics record of a method trained by epochs;
    ``shared_dir`` is where runs of one reproduction share identical work (see TrainContext).
    One process at a time trains a run directory: another one training it makes this a
    one-line error, or, with ``wait``, waits for it to finish. ``tensorboard`` writes the
    metrics as TensorBoard events too (RUN/tensorboard); it is how the run is watched, not what
    it learns, so it is no part of config.json: a run resumes with or without it.
    """
    if tensorboard:
        require_tensorboard()  # a missing package, before anything is read or written
    impl = get_method(method)
    method = impl.name
    device = resolve_device(device)
    if impl.readout_of is not None:
        raise LarError(
            f"'{method}' is not trained on its own: train '{impl.readout_of}' and evaluate that run"
            f" with --method {method}"
        )
    data_path = Path(data_path)
    grid = open_viewgrid(data_path, TRAINING_SPLITS)
    meta = grid.meta
    T = meta.default_T if T is None else int(T)
    check_T(T, meta.grid.shape)
    for split in TRAINING_SPLITS:
        if grid.sizes[split] < 2:
            raise file_error(data_path, f"/{split}: {grid.sizes[split]} instances; training needs at least 2")
    kind = dataset_kind(meta)
    config = resolve_config(impl.config_class.for_kind(kind), config_file, overrides)
    run_config = {
        "method": method,
        "data": str(data_path.resolve()),
        "data_sha256": sha256_file_cached(data_path),
        "dataset": meta.dataset,
        "kind": kind,
        "seed": int(seed),
        "T": T,
        "hparams": config.to_dict(),  # the key predates the word config: kept for old runs
        "lar_version": __version__,
        "lar_commit": source_commit(),  # the training code, which a results table names
        "created": utc_now(),
    }
    run = RunDir(out if out is not None else default_out(data_path, method, T, seed))
    with run.writer(wait, on_wait=lambda message: note(message, quiet)):
        if _prepare_run_dir(run, run_config, resume, overwrite):
            return run
        note(f"run {run.path}: {method}, seed {seed}, T={T}; epochs logged to {run.metrics_path}", quiet)
        context = TrainContext(
            run=run,
            meta=meta,
            train=grid.load_split("train"),
            val=grid.load_split("val"),
            config=config,
            seed=int(seed),
            T=T,
            device=device,
            quiet=quiet,
            on_epoch=on_epoch,
            data_sha256=run_config["data_sha256"],
            shared_dir=None if shared_dir is None else Path(shared_dir),
        )
        with run.tensorboard() if tensorboard else nullcontext():
            impl.train(context)
        run.mark_finished(_summary(run))
    return run
