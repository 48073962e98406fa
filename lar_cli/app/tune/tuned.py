"""The hook of ``lar reproduce --tuned`` (and ``--tune N``): the best.json a study chose for a
method on this very data file and T, which config each row of the table was trained with,
and the rows that ran on their method's defaults marked so."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from lar_cli.app.tune.outputs import read_best
from lar_cli.app.tune.space import declared_space
from lar_cli.core.errors import file_error
from lar_cli.methods import get_method


def tuned_config(tune_dir: str | Path, data: Path, data_sha: str, dataset: str, method: str, T: int) -> Path | None:
    """The best.json chosen for ``method`` on this very data file and T, or None without a study.

    A best.json chosen on another file or for another T is an error, not a silent default.
    """
    path = Path(tune_dir) / dataset / method / "best.json"
    if not path.is_file():
        return None
    best = read_best(path)
    if best.get("data_sha256") != data_sha:
        raise file_error(path, f"was chosen on another data file than {data} (sha256 differs); tune it again")
    if best.get("T") != T:
        raise file_error(path, f"was chosen for T={best.get('T')}; lar reproduce trains {dataset} at T={T}")
    return path


def config_provenance(jobs: Sequence[Any]) -> dict[str, dict[str, Any]]:
    """dataset/method -> which config its runs used: the tuned best.json (chosen on validation,
    with its trial and validation accuracy) or the method's defaults."""
    rows: dict[str, dict[str, Any]] = {}
    for job in jobs:
        key = f"{job.dataset}/{job.method}"
        if key in rows:
            continue
        if job.config_file is None:
            rows[key] = {"config": "defaults"}
            continue
        best = read_best(Path(job.config_file))
        rows[key] = {
            "config": "tuned",
            "best_json": str(job.config_file),
            "chosen_on": best["chosen_on"],
            "chosen_at_T": best["T"],
            "trial": best["trial"],
            "val_acc": best["val_acc"],
            "trials_complete": best["trials_complete"],
            "sampler": best.get("sampler"),
            "params": best["params"],
        }
    return rows


def mark_untuned(records: list[dict[str, Any]], provenance: Mapping[str, Mapping[str, Any]]) -> None:
    """Label the table rows whose method ran on its defaults (on every dataset, or on some), so a
    tuned table never passes an untuned row off as tuned. Methods with nothing to tune are not marked."""
    untuned: dict[str, list[str]] = {}
    datasets: dict[str, set[str]] = {}
    for record in records:
        trained = record.get("run_method", record["method"])
        if not declared_space(get_method(trained).config_class):
            continue
        datasets.setdefault(record["method"], set()).add(record["dataset"])
        if provenance.get(f"{record['dataset']}/{trained}", {}).get("config") == "defaults":
            untuned.setdefault(record["method"], []).append(record["dataset"])
    for record in records:
        where = sorted(set(untuned.get(record["method"], [])))
        if where:
            every = set(where) == datasets[record["method"]]
            record["label"] += " (defaults)" if every else f" (defaults on {', '.join(where)})"
