"""Training speed and memory of the look-ahead active RNN on a SUN360-scale view grid.

Prints one table: seconds per epoch, episodes per second and the fraction of the machine's
dense matmul rate that a training step reaches, for each (threads, batch size), plus the peak
resident memory against the file's float16 feature bytes (and against the train + val splits
that training holds), over what a run does: the view statistics, the epochs and a validation
pass (not timed). The matmul rate is measured in the same run, right before each
configuration, so the ratio stays meaningful on a shared machine; CPU seconds (process time)
are printed beside wall seconds because on a busy machine the process gets only part of a core.
Each configuration is timed over ``--epochs`` epochs: the median and the fastest are printed,
and so is the latency of two small ops (a 32 x 256 add and a 32 x 256 x 256 addmm), because a
training step is bound by small ops and their latency on a shared VM varies up to 2x over
minutes, much more than the large-matmul rate does.

    PYTHONPATH=. python benchmarks/train.py --data /tmp/sun360-scale.h5   # writes it if missing
"""

from __future__ import annotations

import argparse
import math
import resource
import statistics
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from lar_cli.data.statistics import view_statistics
from lar_cli.data.synthetic import write_synthetic_viewgrid
from lar_cli.data.viewgrid import open_viewgrid
from lar_cli.env import ViewGridEnv
from lar_cli.models import ActiveRecognizer
from lar_cli.training.configs import LookaheadConfig
from lar_cli.training.loop import (
    Recipe,
    build_spec,
    episode_accuracy,
    fixed_episodes,
    make_optimizer,
    train_epoch,
)

RECIPE = Recipe(LookaheadConfig)  # the look-ahead active RNN


def matmul_rate(size: int = 1024, seconds: float = 0.5) -> float:
    """Dense float32 matmul rate in FLOP/s at the current thread count."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    a @ b
    n, began = 0, time.perf_counter()
    while time.perf_counter() - began < seconds:
        a @ b
        n += 1
    return 2 * size**3 * n / (time.perf_counter() - began)


def small_op_latency() -> tuple[float, float]:
    """Microseconds of a (32, 256) add and a (32, 256) x (256, 256) addmm: the shared VM's state."""
    x, w, b = torch.randn(32, 256), torch.randn(256, 256), torch.randn(256)
    timings = []
    for op, n in ((lambda: x + x, 20000), (lambda: torch.addmm(b, x, w), 5000)):
        op()
        began = time.perf_counter()
        for _ in range(n):
            op()
        timings.append((time.perf_counter() - began) / n * 1e6)
    return timings[0], timings[1]


def step_flops(model, env, config, batch: int, majority: int) -> int:
    """FLOPs of one training step (rollout, losses, backward), counted by torch."""
    from lar_cli.training.objective import hybrid_loss

    gen = torch.Generator().manual_seed(0)
    inst = torch.arange(batch) % env.n_instances
    with FlopCounterMode(display=False) as counter:
        traj = model.rollout(env, inst, env.random_starts(inst, gen), 5, False, gen)
        hybrid_loss(model, traj, env.labels[inst], majority, config).total.backward()
    model.zero_grad(set_to_none=True)
    return counter.get_total_flops()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("/tmp/lar-sun360-scale.h5"))
    parser.add_argument("--batches", default="32,256")
    parser.add_argument("--threads", default="1,2")
    parser.add_argument("--epochs", type=int, default=3, help="epochs timed per configuration")
    args = parser.parse_args()
    baseline_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # python + torch
    if not args.data.is_file():
        print(f"writing {args.data} (8992 x 12 x 12 x 1024 float16) ...", flush=True)
        write_synthetic_viewgrid(args.data, instances=8992, classes=26, grid=(12, 12), dim=1024)
    grid = open_viewgrid(args.data)
    train, val = grid.load_split("train"), grid.load_split("val")
    feature_bytes = train.feats.nbytes + val.feats.nbytes
    file_bytes = 2 * math.prod(grid.meta.grid.shape) * grid.meta.feature_dim * sum(grid.sizes.values())  # float16
    env, val_env = ViewGridEnv(train, grid.meta), ViewGridEnv(val, grid.meta)
    majority = int(torch.bincount(env.labels).argmax())
    statistics_of_views = view_statistics(train)  # as a run does first, so the peak below is a run's
    val_instances, val_starts = fixed_episodes(val_env, 16, 0, "cpu")
    print(f"data: {args.data} train {len(train)} val {len(val)}; T=5; features held {feature_bytes / 2**30:.2f} GiB")
    print(
        "| threads | batch | s/epoch | CPU s/epoch | s per 7200 episodes (median, fastest) | episodes/s |"
        " step GFLOP | achieved GFLOP/s | matmul GFLOP/s | fraction | add, addmm us |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for threads in (int(x) for x in args.threads.split(",")):
        torch.set_num_threads(threads)
        for batch in (int(x) for x in args.batches.split(",")):
            torch.manual_seed(0)
            config = LookaheadConfig.for_kind("sun360").with_values({"batch_size": batch}, "--batches")
            model = ActiveRecognizer(build_spec(RECIPE, config, env, 5))
            model.sensor.set_standardisation(*statistics_of_views)
            opt = make_optimizer(model, config)
            flops = step_flops(model, env, config, batch, majority)
            rate, (add_us, addmm_us) = matmul_rate(), small_op_latency()
            gen = torch.Generator().manual_seed(0)
            walls, cpu_began = [], time.process_time()
            for _ in range(args.epochs):
                began = time.perf_counter()
                train_epoch(model, opt, env, config, 5, majority, gen)
                walls.append(time.perf_counter() - began)
            per_epoch, fastest = statistics.median(walls), min(walls)
            cpu_per_epoch = (time.process_time() - cpu_began) / args.epochs
            episode_accuracy(model, val_env, val_instances, val_starts, 5, "step", 0)  # memory only
            achieved = flops * math.ceil(env.n_instances / batch) / per_epoch
            per_7200 = 7200 / env.n_instances
            print(
                f"| {threads} | {batch} | {per_epoch:.2f} | {cpu_per_epoch:.2f} |"
                f" {per_7200 * per_epoch:.2f}, {per_7200 * fastest:.2f} | {env.n_instances / per_epoch:.0f} |"
                f" {flops / 1e9:.3f} | {achieved / 1e9:.1f} | {rate / 1e9:.1f} | {achieved / rate:.2f} |"
                f" {add_us:.1f}, {addmm_us:.1f} |",
                flush=True,
            )
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(
        f"peak resident memory {peak / 2**30:.2f} GiB = {peak / file_bytes:.2f} x the file's float16 features"
        f" ({file_bytes / 2**30:.2f} GiB; target <= 1.3), {peak / feature_bytes:.2f} x the train + val features"
        f" held; python + torch alone {baseline_rss / 2**30:.2f} GiB, the rest"
        f" {(peak - baseline_rss) / feature_bytes:.2f} x the features held"
    )


if __name__ == "__main__":
    main()
