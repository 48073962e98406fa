"""Benchmark of ``lar prepare sun360`` against plain baselines, in the same run.

1. projection: our cached single-remap projector vs ``py360convert.e2p`` producing the same
   views (checked: mean absolute difference printed), views/s and the ratio (target >= 20x);
2. GoogLeNet, three runtimes on the same 32 views with the same (random) weights: a plain
   fp32 torchvision eval loop (the baseline), lar's ``TorchExtractor`` (bf16 autocast where
   the CPU is fast at it, channels-last, folded BatchNorm) and OpenVINO (the same folded
   network converted, bf16 where the CPU has it, throughput hint, two batches of 16 in flight):
   images/s, the ratio to the plain loop (target >= 10x for OpenVINO on an AMX CPU) and the
   cosine similarity of their features to the plain loop's;
3. ``prepare sun360`` end to end at the paper's settings (GoogLeNet, 12x12 views at 224 px,
   batch 48) on the fixture panoramas with each runtime: panoramas/s once the network is
   ready (its one-off load and conversion shown apart), and the time that projects to
   SUN360's 8992 panoramas;
4. the built-in benchmark's path: ``--backbone hog`` on synthetic 512x256 panoramas, 12x12
   grid, 64-px views, 32-px thumbnails, end to end (target well under 60 s for 300);
5. peak memory (main process and workers) for two numbers of panoramas: it must stay flat.

Run:  PYTHONPATH=. python benchmarks/prepare.py [--quick] [--cnn-only]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "tests" / "fixtures" / "panoramas"
SUN360_PANORAMAS = 8992


def synthetic_root(root: Path, n: int, size: tuple[int, int] = (256, 512), classes: int = 6) -> Path:
    """``n`` smooth random-colour panoramas (H, W) in ``classes`` category folders."""
    rng = np.random.default_rng(0)
    for i in range(n):
        folder = root / f"class{i % classes}"
        folder.mkdir(parents=True, exist_ok=True)
        coarse = rng.integers(0, 256, size=(8, 16, 3)).astype(np.uint8)
        pano = cv2.resize(coarse, size[::-1], interpolation=cv2.INTER_CUBIC)
        pano = cv2.add(pano, rng.integers(0, 24, size=pano.shape, dtype=np.uint8))
        cv2.imwrite(str(folder / f"p{i:04d}.jpg"), pano)
    return root


def bench_projection(n_panos: int) -> dict:
    import py360convert

    from lar_cli.data.projection import project_views, sun360_grid

    grid = sun360_grid()
    panos = [cv2.imread(str(p)) for p in sorted(FIXTURES.glob("*.jpg"))[:n_panos]]
    project_views(panos[0], grid, 45.0, (224, 224))  # maps built once, as in a real run
    t = time.perf_counter()
    reps = 5
    for _ in range(reps):
        ours = [project_views(p, grid, 45.0, (224, 224)) for p in panos]
    t_ours = (time.perf_counter() - t) / reps
    half = np.tan(np.deg2rad(22.5)) * 223 / 224  # py360convert spans the fov between pixel centres
    fov_p = float(2 * np.rad2deg(np.arctan(half)))
    t = time.perf_counter()
    diffs = []
    for p, views in zip(panos, ours):
        for i, e in enumerate(grid.elevations_deg):
            for j, a in enumerate(grid.azimuths_deg):
                if abs(e) <= 90:
                    ref = py360convert.e2p(p, fov_p, a, e, (224, 224))
                else:
                    mirrored = np.sign(e) * 180 - e  # the same camera, seen over the pole
                    ref = py360convert.e2p(p, fov_p, a + 180, mirrored, (224, 224), in_rot_deg=180)
                diffs.append(np.abs(ref.astype(np.float32) - views[i, j]).mean())
    t_ref = time.perf_counter() - t
    n_views = len(panos) * 144
    return {
        "ours": n_views / t_ours,
        "baseline": n_views / t_ref,
        "unit": "views/s",
        "note": f"mean |diff| {np.mean(diffs):.3f} grey levels over {n_views} views",
    }


def bench_googlenet(batch: int, reps: int) -> list[tuple[str, dict]]:
    """Rows for lar's torch extractor and OpenVINO (when installed), each against the plain
    fp32 loop timed in the same interleaved repetitions."""
    import torch

    from lar_cli.data.features import TorchExtractor, build_extractor, build_torchvision_model
    from lar_cli.data.features.torch_cnn import _replace_classifier

    rng = np.random.default_rng(0)
    views = rng.integers(0, 256, size=(batch, 224, 224, 3), dtype=np.uint8)
    fns = {"torch": TorchExtractor("googlenet", weights="random", seed=0)}
    try:
        fns["openvino"] = build_extractor("googlenet", weights="random", seed=0, runtime="openvino")
    except Exception as exc:  # noqa: BLE001 - the benchmark reports what it could measure
        print(f"OpenVINO left out: {exc}")
    labels = {name: ext.runtime_label for name, ext in fns.items()}
    runs = {name: (lambda ext=ext: ext.submit(views, batch // 2)()) for name, ext in fns.items()}
    runs["torch"] = lambda: fns["torch"](views)  # one batch, as lar's torch path runs it
    plain = build_torchvision_model("googlenet", None, seed=0)  # same weights as the others
    _replace_classifier(plain)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)

    def baseline() -> np.ndarray:
        with torch.inference_mode():
            x = (torch.from_numpy(views).permute(0, 3, 1, 2).float() / 255 - mean) / std
            return plain(x).numpy()

    # Interleave them and keep each one's best repetition, so a burst of load from other
    # jobs on the machine cannot favour any side.
    runs["baseline"] = baseline
    outs = {name: fn() for name, fn in runs.items()}  # warm-up (oneDNN primitives, OpenVINO shapes)
    best = dict.fromkeys(runs, float("inf"))
    for _ in range(reps):
        for name, fn in runs.items():
            t = time.perf_counter()
            outs[name] = fn()
            best[name] = min(best[name], time.perf_counter() - t)
    f_ref = outs["baseline"]
    rows = []
    for name in fns:
        f = outs[name]
        cos = (f * f_ref).sum(1) / np.linalg.norm(f, axis=1) / np.linalg.norm(f_ref, axis=1)
        how = "two batches of 16 in flight" if name == "openvino" else f"one batch of {batch}"
        rows.append(
            (
                f"GoogLeNet, {name} (vs plain fp32 eval)",
                {
                    "ours": batch / best[name],
                    "baseline": batch / best["baseline"],
                    "unit": "images/s",
                    "note": f"{labels[name]}, {how}, best of {reps} interleaved; min cosine vs fp32 {cos.min():.4f}",
                },
            )
        )
    return rows


def run_cnn_child(root: Path, out: Path, runtime: str) -> dict:
    """``prepare_sun360`` at the paper's settings with ``runtime``, in a fresh process: seconds
    in all and seconds spent building the extractor (loading, converting: once per job)."""
    code = (
        "import json, time\n"
        "import lar_cli.data.sun360.job as job\n"
        "from lar_cli.data.sun360 import Sun360Config, prepare_sun360\n"
        "setup = {}\n"
        "def timed(*a, build=job.build_extractor, **k):\n"
        "    t = time.perf_counter(); ext = build(*a, **k); setup['s'] = time.perf_counter() - t\n"
        "    setup['label'] = ext.runtime_label; return ext\n"
        "job.build_extractor = timed\n"
        f"cfg = Sun360Config(weights='random', runtime={runtime!r})\n"
        "t = time.perf_counter()\n"
        f"prepare_sun360({str(root)!r}, {str(out)!r}, cfg, quiet=True)\n"
        "print(json.dumps({'seconds': time.perf_counter() - t, 'setup': setup['s'], 'label': setup['label']}))\n"
    )
    env = dict(os.environ, PYTHONPATH=str(REPO))
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def bench_end_to_end(tmp: Path, n_panos: int) -> list[tuple[str, dict]]:
    """Panoramas/s of ``prepare sun360`` with lar's torch runtime (the baseline) and OpenVINO."""
    root = tmp / "fixture_panos" / "all"
    root.mkdir(parents=True)
    for path in sorted(FIXTURES.glob("*.jpg"))[:n_panos]:
        (root / path.name).write_bytes(path.read_bytes())
    runs = {name: run_cnn_child(root.parent, tmp / f"e2e_{name}.h5", name) for name in ("torch", "openvino")}
    rate = {name: n_panos / (r["seconds"] - r["setup"]) for name, r in runs.items()}
    hours = SUN360_PANORAMAS / rate["openvino"] / 3600
    torch_hours = SUN360_PANORAMAS / rate["torch"] / 3600
    note = (
        f"{runs['openvino']['label']}; {n_panos} fixture panoramas x 144 views, GoogLeNet at 224 px, batch 48; "
        f"setup {runs['openvino']['setup']:.0f} s vs {runs['torch']['setup']:.0f} s (once per job); "
        f"{SUN360_PANORAMAS} panoramas: {hours:.1f} h vs {torch_hours:.1f} h"
    )
    row = {"ours": rate["openvino"], "baseline": rate["torch"], "unit": "panoramas/s", "note": note}
    return [("prepare sun360 end to end, openvino (vs torch)", row)]


def run_child(root: Path, out: Path, workers: int | None) -> dict:
    """One ``prepare_sun360`` run in a fresh process: wall time and peak RSS (MiB).

    The main process reads its own VmHWM (ru_maxrss would carry over this script's peak
    across exec); workers are measured by RUSAGE_CHILDREN (the largest one).
    """
    code = (
        "import json, resource, sys, time\n"
        "from lar_cli.data.sun360 import Sun360Config, prepare_sun360\n"
        f"cfg = Sun360Config(backbone='hog', view_size=64, thumbnails=32, workers={workers!r})\n"
        "t = time.perf_counter()\n"
        f"s = prepare_sun360({str(root)!r}, {str(out)!r}, cfg, quiet=True)\n"
        "dt = time.perf_counter() - t\n"
        "status = open('/proc/self/status').read().split('VmHWM:')[1]\n"
        "me = int(status.split()[0]) / 1024\n"
        "kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024\n"
        "print(json.dumps({'seconds': dt, 'main_mib': me, 'worker_mib': kids}))\n"
    )
    env = dict(os.environ, PYTHONPATH=str(REPO))
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def bench_cnn(quick: bool) -> list[tuple[str, dict]]:
    rows = bench_googlenet(32, 2 if quick else 5)
    with tempfile.TemporaryDirectory() as tmp:
        rows += bench_end_to_end(Path(tmp), 2 if quick else 4)
    return rows


def print_rows(rows: list[tuple[str, dict]]) -> None:
    print(f"\nmachine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the end\n")
    print(f"{'benchmark':<48} {'ours':>10} {'baseline':>10} {'ratio':>7}  unit / note")
    for name, r in rows:
        ratio = r["ours"] / r["baseline"]
        print(f"{name:<48} {r['ours']:>10.2f} {r['baseline']:>10.2f} {ratio:>6.1f}x  {r['unit']}; {r['note']}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer panoramas and repetitions")
    parser.add_argument("--cnn-only", action="store_true", help="only the GoogLeNet runtimes (2 and 3)")
    args = parser.parse_args()
    if args.cnn_only:
        print_rows(bench_cnn(args.quick))
        return
    n_hog = 100 if args.quick else 300
    rows = []
    with tempfile.TemporaryDirectory() as tmp:  # first, before torch is loaded here
        tmp = Path(tmp)
        root = synthetic_root(tmp / "panos", n_hog)
        e2e = run_child(root, tmp / "hog.h5", None)
        single = run_child(root, tmp / "hog1.h5", 0)
        small_root = synthetic_root(tmp / "small", n_hog // 4)
        small = run_child(small_root, tmp / "small.h5", None)
    proj = bench_projection(1 if args.quick else 2)
    rows.append(("projection 12x12 @224 (vs py360convert.e2p)", proj))
    rows += bench_cnn(args.quick)
    rows.append(
        (
            f"hog path, {n_hog} panos 512x256 (vs --workers 0)",
            {
                "ours": n_hog / e2e["seconds"],
                "baseline": n_hog / single["seconds"],
                "unit": "panoramas/s",
                "note": f"{e2e['seconds']:.1f} s end to end (target < 60 s); {single['seconds']:.1f} s in one process",
            },
        )
    )
    print_rows(rows)
    print(f"\npeak memory (hog path, MiB)        {n_hog // 4:>5} panos {n_hog:>5} panos   ratio")
    for key, label in (("main_mib", "main process"), ("worker_mib", "largest worker")):
        print(f"  {label:<32} {small[key]:>10.0f} {e2e[key]:>11.0f}   {e2e[key] / small[key]:.2f}")


if __name__ == "__main__":
    main()
