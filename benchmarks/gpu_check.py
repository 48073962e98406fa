"""The GPU path, checked: lar's CUDA paths run once, each timed against the CPU, in one command.

Nothing in CI has a GPU, so this is the one place lar's CUDA paths are run end to end. On a
machine with CUDA, from the repository root (sized for under 8 minutes on one GPU with 16 cores,
an estimate from CPU figures: it has not run on a GPU yet; ``--epochs 1`` or ``--scenes`` shrink it):

    PYTHONPATH=. python benchmarks/gpu_check.py --out gpu-check

(in a copy of the tree without .git, add ``--commit SHA`` so the report names the code.)

It writes OUT/gpu-check.md and OUT/gpu-check.json (every step's status, seconds and figures, the
lar commit, torch, the GPU's and the CPU's names) and exits 1 when any step failed. The steps:

1. ``lar prepare sun360`` of the eight fixture panoramas (tests/fixtures/panoramas, laid out as
   two categories of four) with GoogLeNet on CUDA, and again on the CPU: the seconds of each and
   the largest difference of their features. The weights are random (``--weights random``): a
   GPU machine here has no internet for the ImageNet file, and the features only need to time the
   CUDA path and agree with the CPU's; they are no recognition figure.
2. ``lar train`` of the active RNN on that file, ``--device cuda`` and ``--device cpu``.
3. One training epoch of the look-ahead active RNN and one of the look-around model at SUN360
   scale (12 x 12 views of 1024-d random features, 6295 training scenes as the SUN360-scale
   file's train split, T = 5), on CUDA and on the CPU, epochs alternating, CUDA synchronised
   before every clock reading.
4. ``lar reproduce`` of a few methods on the fixture file, 1 seed (``lar reproduce`` takes no
   ``--device``: it trains and evaluates on the CPU, and the report says so).

Without CUDA it refuses in one line, unless ``--allow-cpu``: then the same steps run with the
CPU in CUDA's place, to test the script itself (``--tiny`` shrinks every size), and no figure of
that run is a GPU's.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks._grids import random_panorama_grid
from benchmarks._timing import alternating_medians, timed
from lar_cli.core.errors import one_line
from lar_cli.core.provenance import source_commit, utc_now
from lar_cli.data.statistics import view_statistics
from lar_cli.data.viewgrid import open_viewgrid
from lar_cli.env import ViewGridEnv
from lar_cli.methods.registry import get_method
from lar_cli.models import ActiveRecognizer
from lar_cli.training.completion import completion_epoch, completion_spec
from lar_cli.training.completion_targets import fit_targets, grid_targets
from lar_cli.training.loop import build_spec, make_optimizer, train_epoch

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "tests" / "fixtures" / "panoramas"
# Two categories of four, the smallest layout that gives lar train a train and a val split.
CATEGORIES = {"open": ("forest", "night", "sunrise", "sunset"), "built": ("city", "courtyard", "interior", "studio")}
REPORT = "gpu-check"
SUN360_CLASSES = 26  # the paper's SUN360 categories, as the SUN360-scale file's


@dataclass(frozen=True)
class Sizes:
    """How large each step is: the defaults fit a GPU machine's few minutes; ``TINY`` tests the script."""

    grid: str = "12x12"  # the fixture file's views (prepare)
    view_size: int = 224  # GoogLeNet's input
    train_epochs: int = 2  # lar train's max_epochs
    scenes: int = 6295  # SUN360-scale training scenes (the 8992-scene file's 70 % train split)
    features: int = 1024  # GoogLeNet's feature size
    epochs: int = 3  # timed epochs per device (their median is the figure)
    epoch_episodes: int | None = None  # min_epoch_episodes (None: the method's; SUN360 scale passes it anyway)
    methods: str = "single-view,active-rnn"  # lar reproduce --methods


TINY = Sizes("2x3", view_size=32, train_epochs=1, scenes=64, features=64, epochs=1, epoch_episodes=64, methods="chance")


@dataclass
class Devices:
    """The device under test (cuda, or the CPU with --allow-cpu) and the CPU it is compared with."""

    target: str
    baseline: str = "cpu"


@dataclass
class Step:
    """One check: ``run`` returns its figures or raises; ``needs`` the steps whose output it reads."""

    key: str
    title: str
    run: Callable[[], dict[str, Any]]
    needs: tuple[str, ...] = ()


class StepError(Exception):
    """A step's failure, already in the one line the report shows."""


# ------------------------------------------------------------------------------ the machine


def cpu_model() -> str:
    """The CPU's marketing name (from /proc/cpuinfo on Linux), the figures' other half."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.partition(":")[2].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def environment(devices: Devices, commit: str | None) -> dict[str, Any]:
    """What the figures were measured with, so a reader can tell one machine's from another's."""
    on_cuda = devices.target.startswith("cuda")
    return {
        "created": utc_now(),
        "lar_commit": source_commit() or commit or "unknown (not a git checkout; pass --commit)",
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "cudnn": torch.backends.cudnn.version() if on_cuda else None,
        "device": torch.cuda.get_device_name(devices.target) if on_cuda else f"{devices.target} (--allow-cpu)",
        "cpu": cpu_model(),
        "cpu_cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
    }


def choose_devices(allow_cpu: bool) -> Devices:
    """cuda when torch sees a GPU; the CPU in its place only when asked (else a one-line refusal)."""
    if torch.cuda.is_available():
        return Devices("cuda")
    if allow_cpu:
        return Devices("cpu")
    built = f"CUDA {torch.version.cuda}" if torch.version.cuda else "no CUDA"
    raise SystemExit(
        f"gpu_check: no CUDA device here (torch {torch.__version__}, built with {built}); run it on a GPU"
        " machine, or pass --allow-cpu to test the script on the CPU"
    )


def synchronise(device: str) -> None:
    """Wait for the device's queued kernels, so a clock read after it has seen them finish."""
    if device.startswith("cuda"):
        torch.cuda.synchronize(device)


# ------------------------------------------------------------------------- lar as a process


def lar(args: list[str], log: Path, timeout: int) -> None:
    """Run ``python -m lar_cli ARGS`` from this tree (its output into ``log``); a failure as
    :class:`StepError` with lar's own one-line error."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    command = [sys.executable, "-m", "lar_cli", *args]
    try:
        done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise StepError(f"lar {args[0]} ran past --timeout {timeout} s") from None
    log.write_text(f"$ {' '.join(command)}\n{done.stdout}{done.stderr}")
    if done.returncode:
        lines = [line for line in done.stderr.splitlines() if line.strip()] or ["(no message)"]
        raise StepError(f"lar {args[0]} exited {done.returncode}: {lines[-1].strip()} (log: {log})")


def lay_out_fixtures(root: Path) -> Path:
    """The fixture panoramas copied into category folders, the layout lar prepare sun360 reads."""
    for category, names in CATEGORIES.items():
        (root / category).mkdir(parents=True)
        for name in names:
            shutil.copy(FIXTURES / f"{name}.jpg", root / category)
    return root


def prepare(panoramas: Path, out: Path, device: str, sizes: Sizes, log: Path, timeout: int) -> dict[str, Any]:
    """``lar prepare sun360`` with random GoogLeNet weights on ``device``, fp32 through torch on
    both devices (the same arithmetic, so the features can be compared)."""
    args = ["prepare", "sun360", str(panoramas), str(out), "--backbone", "googlenet", "--weights", "random"]
    args += ["--runtime", "torch", "--precision", "fp32", "--device", device, "--grid", sizes.grid]
    lar([*args, "--view-size", str(sizes.view_size), "--quiet"], log, timeout)
    return {"file": out.name, "sizes": open_viewgrid(out).sizes}


def features_agree(a: Path, b: Path, tolerance: float) -> dict[str, Any]:
    """The two files' features side by side: the same panoramas and shapes, finite, and within
    ``tolerance`` of each other relative to the largest feature (TF32 convolutions and float16
    storage differ a little; a broken path differs a lot)."""
    one, other = open_viewgrid(a), open_viewgrid(b)
    worst, largest = 0.0, 0.0
    for split in one.sizes:
        x, y = one.load_split(split), other.load_split(split)
        if x.ids != y.ids or x.feats.shape != y.feats.shape:
            raise StepError(f"{split}: {a.name} and {b.name} hold different panoramas or shapes")
        xf, yf = x.feats.astype(np.float32), y.feats.astype(np.float32)
        if not (np.isfinite(xf).all() and np.isfinite(yf).all()):
            raise StepError(f"{split}: a feature is NaN or infinite")
        worst, largest = max(worst, float(np.abs(xf - yf).max())), max(largest, float(np.abs(yf).max()))
    relative = worst / max(largest, 1e-12)
    figures = {"max_abs_diff": worst, "max_abs_feature": largest, "relative": relative, "tolerance": tolerance}
    if relative > tolerance:
        raise StepError(f"features differ by {worst:.3g} ({relative:.3g} of the largest, over --tolerance {tolerance})")
    return figures


def train(data: Path, run: Path, device: str, sizes: Sizes, log: Path, timeout: int) -> dict[str, Any]:
    """``lar train`` of the active RNN on ``device`` for ``train_epochs`` epochs, and that it finished."""
    args = ["train", str(data), "--method", "active-rnn", "--device", device, "--out", str(run), "--quiet"]
    lar([*args, "--set", f"max_epochs={sizes.train_epochs}"], log, timeout)
    if not (run / "finished.json").is_file():
        raise StepError(f"lar train exited 0 but {run} holds no finished.json")
    return {"epochs": len((run / "metrics.jsonl").read_text().splitlines())}


def reproduce(data: Path, out: Path, sizes: Sizes, log: Path, timeout: int) -> dict[str, Any]:
    """``lar reproduce`` of ``sizes.methods`` with 1 seed, and that it wrote results.md."""
    lar(
        ["reproduce", str(data), "--seeds", "1", "--methods", sizes.methods, "--out", str(out), "--quiet"], log, timeout
    )
    if not (out / "results.md").is_file():
        raise StepError(f"lar reproduce exited 0 but wrote no {out / 'results.md'}")
    return {"methods": sizes.methods, "device": "cpu (lar reproduce takes no --device)"}


# ------------------------------------------------------------------------- SUN360-scale epochs


def sun360_config(method: str, sizes: Sizes):
    """``method``'s recipe and its SUN360 options (an epoch of ``sizes.epoch_episodes`` if given)."""
    recipe = get_method(method).recipe
    config = recipe.config.for_kind("sun360")
    if sizes.epoch_episodes is not None:
        config = config.with_values({"min_epoch_episodes": sizes.epoch_episodes}, "epoch_episodes")
    return recipe, config


def recognition_epoch(method: str, split, meta, devices: Devices, sizes: Sizes) -> dict[str, Callable[[], object]]:
    """One training epoch of ``method`` (a recognition row) per device, from the same initial
    weights and standardisation, as calls that return once the device is done."""
    recipe, config = sun360_config(method, sizes)
    torch.manual_seed(0)
    model = ActiveRecognizer(build_spec(recipe, config, ViewGridEnv(split, meta), meta.default_T))
    model.sensor.set_standardisation(*view_statistics(split))
    majority = int(np.bincount(split.labs).argmax())

    def on(device: str) -> Callable[[], object]:
        env, here = ViewGridEnv(split, meta, device=device), copy.deepcopy(model).to(device)
        optimizer, generator = make_optimizer(here, config), torch.Generator(device).manual_seed(0)
        return lambda: (
            train_epoch(here, optimizer, env, config, meta.default_T, majority, generator),
            synchronise(device),
        )

    return {"target": on(devices.target), "baseline": on(devices.baseline)}


def look_around_epoch(split, meta, devices: Devices, sizes: Sizes) -> dict[str, Callable[[], object]]:
    """One training epoch of the look-around model (the learned policy, ``look-around``) per
    device, from the same initial weights and targets, as calls that return once the device is done."""
    recipe, config = sun360_config("look-around", sizes)
    torch.manual_seed(0)
    model = ActiveRecognizer(completion_spec(recipe, config, ViewGridEnv(split, meta), meta.default_T))
    model.sensor.set_standardisation(*view_statistics(split))
    fit_targets(model.decoder, split)

    def on(device: str) -> Callable[[], object]:
        env, here = ViewGridEnv(split, meta, device=device), copy.deepcopy(model).to(device)
        targets = grid_targets(here.decoder, env)
        optimizer, generator = make_optimizer(here, config), torch.Generator(device).manual_seed(0)
        return lambda: (
            completion_epoch(here, optimizer, env, targets, config, meta.default_T, generator),
            synchronise(device),
        )

    return {"target": on(devices.target), "baseline": on(devices.baseline)}


def time_epochs(epochs: dict[str, Callable[[], object]], devices: Devices, repeats: int) -> dict[str, Any]:
    """The median seconds of ``repeats`` epochs on each device, alternating; the baseline's
    (the CPU's) over the target's."""
    for device in (devices.target, devices.baseline):
        synchronise(device)  # setup's copies are done before the first clock
    medians = alternating_medians({name: timed(epoch) for name, epoch in epochs.items()}, repeats)
    return {
        "target_s": medians["target"],
        "baseline_s": medians["baseline"],
        "baseline_over_target": medians["baseline"] / medians["target"],
        "epochs_each": repeats,
    }


# ------------------------------------------------------------------------------- the steps


def steps(out: Path, devices: Devices, sizes: Sizes, tolerance: float, timeout: int) -> list[Step]:
    """The checks in order; each reads only what the steps it ``needs`` wrote (its lar output
    goes to OUT/logs/KEY.log)."""
    target, base = devices.target, devices.baseline
    panoramas, fixture, baseline = out / "panoramas", out / "fixture.h5", out / "fixture-baseline.h5"
    grid: dict[str, Any] = {}

    def log(key: str) -> Path:
        return out / "logs" / f"{key}.log"

    def make_grid() -> dict[str, Any]:
        grid["split"], grid["meta"] = random_panorama_grid(sizes.scenes, sizes.features, SUN360_CLASSES, 5)
        return {"scenes": sizes.scenes, "features": sizes.features, "grid": "12x12", "T": 5}

    def lookahead() -> dict[str, Any]:
        epochs = recognition_epoch("lookahead-active-rnn", grid["split"], grid["meta"], devices, sizes)
        return time_epochs(epochs, devices, sizes.epochs)

    def look_around() -> dict[str, Any]:
        return time_epochs(look_around_epoch(grid["split"], grid["meta"], devices, sizes), devices, sizes.epochs)

    return [
        Step("prepare", f"lar prepare sun360, GoogLeNet (random weights) on {target}",
             lambda: prepare(lay_out_fixtures(panoramas), fixture, target, sizes, log("prepare"), timeout)),
        Step("prepare-baseline", f"lar prepare sun360, the same on {base}",
             lambda: prepare(panoramas, baseline, base, sizes, log("prepare-baseline"), timeout), ("prepare",)),
        Step("features", f"the features of {target} and {base} agree",
             lambda: features_agree(fixture, baseline, tolerance), ("prepare", "prepare-baseline")),
        Step("train", f"lar train active-rnn on {target}",
             lambda: train(fixture, out / "train", target, sizes, log("train"), timeout), ("prepare",)),
        Step("train-baseline", f"lar train active-rnn on {base}",
             lambda: train(fixture, out / "train-baseline", base, sizes, log("train-baseline"), timeout),
             ("prepare",)),
        Step("grid", "a SUN360-scale grid of random features in memory", make_grid),
        Step("epoch-lookahead", f"a look-ahead active RNN epoch, {target} vs {base}", lookahead, ("grid",)),
        Step("epoch-look-around", f"a look-around epoch, {target} vs {base}", look_around, ("grid",)),
        Step("reproduce", "lar reproduce, 1 seed, on the fixture file",
             lambda: reproduce(fixture, out / "reproduce", sizes, log("reproduce"), timeout), ("prepare",)),
    ]  # fmt: skip


def run_step(step: Step, done: dict[str, dict[str, Any]], number: str) -> dict[str, Any]:
    """One step's record: ok with its seconds and figures, failed with its one-line error, or
    skipped when a step it needs did not succeed. Prints a progress line before and after."""
    record: dict[str, Any] = {"key": step.key, "title": step.title, "seconds": None, "figures": {}, "error": None}
    missing = [key for key in step.needs if done[key]["status"] != "ok"]
    if missing:
        print(f"[{number}] {step.title}: skipped (needs {', '.join(missing)})", flush=True)
        return {**record, "status": "skipped", "error": f"needs {', '.join(missing)}, which did not succeed"}
    print(f"[{number}] {step.title} ...", flush=True)
    began = time.perf_counter()
    try:
        record["figures"] = step.run()
        record["status"] = "ok"
    except Exception as exc:  # the report says which step failed and why; the others still run
        record["status"], record["error"] = "failed", one_line(exc)
    record["seconds"] = time.perf_counter() - began
    print(f"[{number}] {record['status']} in {record['seconds']:.1f} s {record['error'] or ''}".rstrip(), flush=True)
    return record


# ------------------------------------------------------------------------------ the report


PROCESSES = {
    "lar prepare sun360 (process wall)": ("prepare", "prepare-baseline"),
    "lar train (process wall)": ("train", "train-baseline"),
}
EPOCHS = {"look-ahead active RNN epoch (median)": "epoch-lookahead", "look-around epoch (median)": "epoch-look-around"}


def ratios(records: dict[str, dict[str, Any]]) -> list[tuple[str, float, float]]:
    """(what, baseline seconds, target seconds) of every comparison whose sides all succeeded."""
    ok = {key for key, record in records.items() if record["status"] == "ok"}  # a report in progress lacks some
    rows = []
    for what, (target, base) in PROCESSES.items():
        if {target, base} <= ok:
            rows.append((what, records[base]["seconds"], records[target]["seconds"]))
    for what, key in EPOCHS.items():
        if key in ok:
            rows.append((what, records[key]["figures"]["baseline_s"], records[key]["figures"]["target_s"]))
    return rows


def markdown(report: dict[str, Any], devices: Devices) -> str:
    """The report as a page: the machine, the note on the weights, every step, the ratios."""
    env = report["environment"]
    lines = ["# lar GPU check", ""]
    lines += [f"- {key}: {value}" for key, value in env.items()]
    lines += [f"- sizes: {report['sizes']}", ""]
    lines += [
        "The fixture file's features are of **random** GoogLeNet weights (`--weights random`): they",
        "time the CUDA path and check it against the CPU's, and are no recognition figure. Both",
        "devices ran it in fp32 through torch (`--precision auto` would take bf16 on a bf16 GPU).",
        "The process walls include each command's start-up. `lar reproduce` takes no `--device`,",
        "so its step ran on the CPU.",
        "",
    ]
    if not devices.target.startswith("cuda"):
        lines += ["**--allow-cpu: the CPU stood in for CUDA; no figure here is a GPU's.**", ""]
    lines += ["| step | status | seconds | figures |", "| --- | --- | ---: | --- |"]
    for r in report["steps"]:
        seconds = "" if r["seconds"] is None else f"{r['seconds']:.1f}"
        detail = r["error"] if r["error"] else json.dumps(r["figures"])
        lines.append(f"| {r['title']} | {r['status']} | {seconds} | {detail} |")
    lines += ["", f"| what | {devices.baseline} s | {devices.target} s | {devices.baseline} / {devices.target} |"]
    lines.append("| --- | ---: | ---: | ---: |")
    by_key = {r["key"]: r for r in report["steps"]}
    lines += [f"| {what} | {base:.2f} | {target:.2f} | {base / target:.1f}x |" for what, base, target in ratios(by_key)]
    return "\n".join(lines) + "\n"


def write_report(out: Path, report: dict[str, Any], devices: Devices) -> None:
    """OUT/gpu-check.json (every figure) and OUT/gpu-check.md (the same, to read)."""
    (out / f"{REPORT}.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / f"{REPORT}.md").write_text(markdown(report, devices))


# ---------------------------------------------------------------------------------- main


def parse_args() -> argparse.Namespace:
    """The command line; the sizes default to ones that fit a GPU machine's few minutes."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(REPORT), help="a new or empty folder for the report")
    parser.add_argument("--allow-cpu", action="store_true", help="without CUDA, run on the CPU (tests the script)")
    parser.add_argument("--tiny", action="store_true", help="the smallest sizes, for testing the script")
    parser.add_argument("--scenes", type=int, help=f"SUN360-scale training scenes (default {Sizes.scenes})")
    parser.add_argument("--epochs", type=int, help=f"timed epochs per device (default {Sizes.epochs})")
    parser.add_argument("--methods", help=f"lar reproduce --methods (default {Sizes.methods})")
    parser.add_argument("--tolerance", type=float, default=0.05, help="largest relative feature difference")
    parser.add_argument("--timeout", type=int, default=300, help="seconds each lar command may run")
    parser.add_argument("--commit", help="the lar commit, where this tree is not a git checkout")
    args = parser.parse_args()
    if (args.scenes is not None and args.scenes < 2) or (args.epochs is not None and args.epochs < 1):
        raise SystemExit("gpu_check: --scenes must be at least 2 and --epochs at least 1")
    if args.out.exists() and (not args.out.is_dir() or any(args.out.iterdir())):
        raise SystemExit(
            f"gpu_check: --out {args.out} is not a new or empty folder (an earlier check's?): give another"
        )
    args.out = args.out.resolve()  # the lar commands run from the repository root
    return args


def sizes_of(args: argparse.Namespace) -> Sizes:
    """The preset (--tiny or the defaults) with the flags given on top."""
    flags = {key: getattr(args, key) for key in ("scenes", "epochs", "methods") if getattr(args, key) is not None}
    return replace(TINY if args.tiny else Sizes(), **flags)


def main() -> int:
    args = parse_args()
    devices = choose_devices(args.allow_cpu)
    sizes = sizes_of(args)
    (args.out / "logs").mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {"environment": environment(devices, args.commit), "sizes": asdict(sizes), "steps": []}
    print(f"gpu_check: {report['environment']['device']}, lar {report['environment']['lar_commit']}", flush=True)
    done: dict[str, dict[str, Any]] = {}
    plan = steps(args.out, devices, sizes, args.tolerance, args.timeout)
    for k, step in enumerate(plan, 1):
        done[step.key] = run_step(step, done, f"{k}/{len(plan)}")
        report["steps"].append(done[step.key])
        write_report(args.out, report, devices)  # a check cut short still leaves its finished steps
    failed = [r["key"] for r in report["steps"] if r["status"] != "ok"]
    print(f"gpu_check: report in {args.out / REPORT}.md; " + (f"not ok: {', '.join(failed)}" if failed else "all ok"))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
