"""What the look-around task costs: a look-around training epoch against a recognition epoch.

Builds an in-memory grid of the built-in SUN360-like benchmark's shape (300 training scenes of
12 x 12 views, 388-d features, 35 moves, T = 5) and trains, at the defaults (steps of 128
episodes, epochs of 2,048), a random-recurrent recogniser (the baseline) and a look-around model
on random moves (the same episodes, plus the DECODER of all 144 views' targets after every step),
alternating their epochs so both see the same load on a shared machine. Prints the median
seconds per epoch of each and the ratio.

    PYTHONPATH=$PWD python benchmarks/lookaround_cost.py [--epochs 3] [--threads 1] [--decoder-width 256 --target-dim 16]
        [--decoded-views 16]
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import torch

from benchmarks._grids import random_panorama_grid
from benchmarks._timing import alternating_medians, ratio_table, timed
from lar_cli.env import ViewGridEnv
from lar_cli.methods import get_method
from lar_cli.models import ActiveRecognizer
from lar_cli.training.completion import completion_epoch, completion_spec
from lar_cli.training.completion_targets import fit_targets, grid_targets
from lar_cli.training.configs import CompletionConfig, MemoryConfig
from lar_cli.training.loop import build_spec, make_optimizer, train_epoch

RECOGNITION, LOOK_AROUND = get_method("random-recurrent").recipe, get_method("look-around-random").recipe


def recognition(env: ViewGridEnv):
    """One epoch of a fresh random-recurrent recogniser, as a call that returns its seconds."""
    torch.manual_seed(0)
    config = MemoryConfig.for_kind("sun360")
    model = ActiveRecognizer(build_spec(RECOGNITION, config, env, 5))
    optimizer, generator = make_optimizer(model, config), torch.Generator().manual_seed(0)

    return timed(lambda: train_epoch(model, optimizer, env, config, 5, 0, generator))


def look_around(env: ViewGridEnv, split, **options):
    """One epoch of a fresh look-around model on random moves (``options``: CompletionConfig's,
    e.g. a smaller decoder), as a call that returns its seconds."""
    torch.manual_seed(0)
    config = replace(CompletionConfig.for_kind("sun360"), **options)
    model = ActiveRecognizer(completion_spec(LOOK_AROUND, config, env, 5))
    fit_targets(model.decoder, split)
    targets = grid_targets(model.decoder, env)
    optimizer, generator = make_optimizer(model, config), torch.Generator().manual_seed(0)

    return timed(lambda: completion_epoch(model, optimizer, env, targets, config, 5, generator))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=300)
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--decoder-width", type=int, default=256, help="the smaller decoder's hidden layer")
    parser.add_argument("--target-dim", type=int, default=16, help="the smaller decoder's target size")
    parser.add_argument("--decoded-views", type=int, default=16, help="views a batch decodes in the sampled row")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    split, meta = random_panorama_grid(args.scenes, 388, 10, 5)
    env = ViewGridEnv(split, meta)
    smaller = {"decoder_width": args.decoder_width, "target_dim": args.target_dim}
    medians = alternating_medians(
        {
            "recognition": recognition(env),
            "look-around": look_around(env, split),
            "smaller": look_around(env, split, **smaller),
            "sampled": look_around(env, split, decoded_views=args.decoded_views),
        },
        args.epochs,
    )
    print(f"{args.scenes} scenes, {env.n_moves} moves, T = 5, {args.epochs} epochs each, {args.threads} thread(s)\n")
    rows = {
        "recognition, random-recurrent (baseline)": medians["recognition"],
        "look-around on random moves (look-around-random)": medians["look-around"],
        f"the same, decoder_width={args.decoder_width}, target_dim={args.target_dim}": medians["smaller"],
        f"the same, decoded_views={args.decoded_views} of 144 a batch": medians["sampled"],
    }
    print(ratio_table("training epoch", rows))


if __name__ == "__main__":
    main()
