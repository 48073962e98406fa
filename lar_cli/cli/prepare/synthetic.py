"""``lar prepare synthetic``: the built-in benchmark, as raw data or directly as a view grid."""

from __future__ import annotations

from pathlib import Path

import click

from lar_cli.cli.common import parse_size, quiet_option
from lar_cli.data import synthetic


@click.command("synthetic")
@click.argument("out", type=click.Path())
@click.option("--features-only", is_flag=True, help="Write OUT as a view-grid .h5 of features directly.")
@click.option("--seed", type=int, default=0, show_default=True, help="Fixes every random choice.")
@click.option(
    "--version",
    "version",
    type=click.Choice([str(v) for v in synthetic.VERSIONS]),
    default=str(synthetic.LATEST),
    show_default=True,
    help="Benchmark version: 2 (objects point to their partners) or 1 (objects along the horizon).",
)
@click.option(
    "--categories",
    type=click.IntRange(2, 200),
    default=10,
    show_default=True,
    help="Scene categories of the panoramas.",
)
@click.option(
    "--per-category",
    type=click.IntRange(1),
    default=None,
    help="Panoramas per category  [default: the size lar reproduce prepares: "
    + ", ".join(f"version {v}: {scale.per_category}" for v, scale in synthetic.BUILTIN_SCALES.items())
    + "]",
)
@click.option("--pano-size", default="512x256", show_default=True, help="Panorama WIDTHxHEIGHT (2:1).")
@click.option(
    "--objects",
    type=click.IntRange(2),
    default=24,
    show_default=True,
    help="Turntable objects, 6 videos each (3 train / 3 test); GERMS has 136.",
)
@click.option(
    "--instances",
    type=click.IntRange(1),
    default=8992,
    show_default=True,
    help="--features-only: instances (SUN360 has 8992).",
)
@click.option(
    "--classes", type=click.IntRange(2), default=26, show_default=True, help="--features-only: classes (SUN360 has 26)."
)
@click.option("--grid", default="12x12", show_default=True, help="--features-only: ELEVxAZIM grid.")
@click.option(
    "--dim",
    type=click.IntRange(1),
    default=1024,
    show_default=True,
    help="--features-only: feature dimension (GoogLeNet: 1024).",
)
@quiet_option
def command(
    out: str,
    features_only: bool,
    seed: int,
    version: str,
    categories: int,
    per_category: int | None,
    pano_size: str,
    objects: int,
    instances: int,
    classes: int,
    grid: str,
    dim: int,
    quiet: bool,
) -> None:
    """Write the built-in synthetic benchmark to OUT.

    By default OUT is a folder that receives SUN360-like panoramas in OUT/panoramas/<category>/
    (read by `lar prepare sun360`) and a GERMS-like turntable set in OUT/germs/ (read by
    `lar prepare germs`). With --features-only, OUT is a view-grid file written directly.
    See docs/benchmark.md for what the two versions are made of.
    """
    number = int(version)
    if features_only:
        path = synthetic.write_synthetic_viewgrid(
            out,
            instances=instances,
            classes=classes,
            grid=parse_size(grid, "--grid"),
            dim=dim,
            seed=seed,
            quiet=quiet,
            version=number,
        )
        click.echo(f"wrote {path}")
        return
    if Path(out).suffix in {".h5", ".hdf5"}:
        raise click.BadParameter("OUT is a folder here; add --features-only to write a .h5", param_hint="OUT")
    per_category = per_category or synthetic.BUILTIN_SCALES[number].per_category
    panoramas = synthetic.write_synthetic_panoramas(
        out,
        categories=categories,
        per_category=per_category,
        pano_size=parse_size(pano_size, "--pano-size"),
        seed=seed,
        quiet=quiet,
        version=number,
    )
    germs = synthetic.write_synthetic_germs(out, objects=objects, seed=seed, version=number)
    click.echo(f"wrote {categories * per_category} panoramas to {panoramas}\nwrote turntable to {germs}")
