"""What a study leaves in its folder (trials.csv, trials.png, best.json: the config chosen
on validation, as ``lar train --config`` reads it), and best.json read back: one checked, and
every one under a TUNE_DIR as a Markdown table."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

from optuna.trial import TrialState

from lar_cli import __version__
from lar_cli.app.train import read_config_file
from lar_cli.app.tune.study import Target
from lar_cli.app.tune.trials import as_text
from lar_cli.core.errors import file_error
from lar_cli.core.provenance import atomic_path, utc_now, write_json_atomic, write_text_atomic


def _trial_rows(study: Any) -> tuple[list[str], list[dict[str, Any]]]:
    trials = study.get_trials(deepcopy=False)
    keys = list(dict.fromkeys(k for t in trials for k in t.params))
    rows = [
        {
            "trial": t.number,
            "state": t.state.name,
            "val_acc": "" if t.value is None else repr(t.value),
            "seconds": f"{t.user_attrs.get('seconds', 0.0):.2f}",
            "seed": t.user_attrs.get("seed", ""),
            **{k: as_text(t.params[k]) if k in t.params else "" for k in keys},
            "error": t.user_attrs.get("error", "interrupted" if t.state == TrialState.FAIL else ""),
        }
        for t in trials
    ]
    return ["trial", "state", "val_acc", "seconds", "seed", *keys, "error"], rows


def write_trials_csv(study: Any, path: Path) -> None:
    header, rows = _trial_rows(study)
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=header, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    write_text_atomic(path, buffer.getvalue())


def plot_trials(study: Any, path: Path, title: str) -> None:
    """Validation accuracy of every complete trial against its number, and the best so far."""
    from lar_cli.evaluation.plots import pyplot

    plt = pyplot()
    done = [(t.number, t.value) for t in study.get_trials(deepcopy=False) if t.state.name == "COMPLETE"]
    fig, ax = plt.subplots(figsize=(6, 4))
    if done:
        numbers, values = zip(*done)
        ax.plot(numbers, values, "o", alpha=0.6, label="trial")
        ax.step(numbers, [max(values[: i + 1]) for i in range(len(values))], where="post", label="best so far")
        ax.legend(loc="lower right")
    ax.set_xlabel("trial")
    ax.set_ylabel("validation accuracy at T")
    ax.set_title(title)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def best_config(target: Target, study: Any, sampler: str) -> dict[str, Any] | None:
    """The chosen config as ``lar train --config`` reads it (``hparams``), with how it was chosen."""
    complete = [t for t in study.get_trials(deepcopy=False) if t.state.name == "COMPLETE"]
    if not complete:
        return None
    best = max(complete, key=lambda t: (t.value, -t.number))
    return {
        "hparams": target.config_for(best.params).to_dict(),
        "chosen_on": "validation",
        "objective": "validation accuracy at T (best epoch)",
        "method": target.method,
        "dataset": target.dataset,
        "data": str(target.data),
        "data_sha256": target.data_sha256,
        "T": target.T,
        "trial": best.number,
        "val_acc": best.value,
        "params": dict(best.params),
        "trials_complete": len(complete),
        "sampler": sampler,
        "space": target.space.to_dict(),
        "lar_version": __version__,
        "created": utc_now(),
    }


def write_outputs(target: Target, study: Any, sampler: str) -> list[Path]:
    """best.json (when a trial completed), trials.csv and trials.png in the study's folder."""
    folder = target.folder
    paths = [folder / "trials.csv", folder / "trials.png"]
    write_trials_csv(study, paths[0])
    plot_trials(study, paths[1], f"{target.dataset} / {target.method} (T={target.T})")
    chosen = best_config(target, study, sampler)
    if chosen is not None:
        write_json_atomic(folder / "best.json", chosen)
        paths.insert(0, folder / "best.json")
    return paths


# ------------------------------------------------------------------------------------- summary


def find_studies(tune_dir: str | Path) -> list[Path]:
    """Every best.json under TUNE_DIR/<dataset>/<method>/, sorted."""
    root = Path(tune_dir)
    if not root.is_dir():
        raise file_error(root, "no such directory")
    return sorted(root.glob("*/*/best.json"))


def read_best(path: Path) -> dict[str, Any]:
    """A best.json, checked enough to be used as a config."""
    loaded = read_config_file(path)
    whole = json.loads(path.read_text(encoding="utf-8"))
    if whole.get("chosen_on") != "validation" or not isinstance(loaded, dict):
        raise file_error(path, "is not a best.json written by lar tune")
    return whole


def summary_table(tune_dir: str | Path) -> str:
    """The chosen configs under ``tune_dir`` as a Markdown table (the searched keys only)."""
    found = [read_best(p) for p in find_studies(tune_dir)]
    if not found:
        raise file_error(Path(tune_dir), "holds no tuned study (no */*/best.json)")
    lines = ["| dataset | method | T | trials | val acc | chosen config |", "| --- | --- | --- | --- | --- | --- |"]
    for best in found:
        chosen = ", ".join(
            f"{k}={as_text(v) if not isinstance(v, float) else f'{v:.4g}'}" for k, v in best["params"].items()
        )
        lines.append(
            f"| {best['dataset']} | {best['method']} | {best['T']} | {best['trials_complete']} |"
            f" {100 * best['val_acc']:.2f} | {chosen} |"
        )
    return "\n".join(lines) + "\n"
