"""lar from Python: open a view-grid file, load a finished run, let its policy look around (at
instances of a file, or at a panorama of one's own), score it and draw what it chose.

The same composition as the commands (``lar eval``, ``lar show``, ``lar prepare sun360``) under
a handful of names, so that a script needs one import (docs/api.md)::

    from lar_cli import api

    run = api.load_run("runs/tiny/active-rnn-T3-seed0")
    data = api.open_data(run.data_path)  # the test split
    looks = run.look(data, instances=[0, 1])  # looks.probabilities: (2, T, C)
    api.evaluate(run, data).per_step  # what lar eval prints for the run
    api.draw(looks, "views.png")  # what lar show draws

It sits beside the CLI, above ``app`` (docs/architecture.md): nothing in ``lar_cli`` imports it.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lar_cli.core.devices import resolve_device
from lar_cli.core.errors import LarError, file_error
from lar_cli.core.runs import RunDir
from lar_cli.data.features import FeatureExtractor, build_extractor
from lar_cli.data.projection import project_views
from lar_cli.data.sun360.rendering import PanoramaError, is_two_to_one, load_panorama
from lar_cli.data.viewgrid import SPLITS, GridSpec, SplitData, ViewGrid, ViewGridMeta, open_viewgrid
from lar_cli.env import ViewGridEnv
from lar_cli.evaluation import pictures
from lar_cli.evaluation.evaluate import check_applies, method_reading, run_config, run_data_path, score_per_step
from lar_cli.evaluation.protocol import Protocol
from lar_cli.methods import Method

__all__ = ["Data", "Episodes", "Run", "Scores", "draw", "evaluate", "load_run", "open_data"]

PREPARE_BATCH = 48  # lar prepare sun360's --batch-size default, for files that do not record theirs

PanoramaImage = str | Path | np.ndarray  # a panorama: its file, or its RGB uint8 pixels (H, 2H, 3)


@dataclass
class Data:
    """One split of a view-grid file, in memory: what a run looks at and is scored on."""

    path: Path
    split: str
    meta: ViewGridMeta  # the file's grid, classes, moves and how its features were made
    grid: ViewGrid  # the opened file, where thumbnails are read from when episodes are drawn
    arrays: SplitData  # features (N, n_elev, n_azim, F) float16, labels, ids, which views exist

    def __len__(self) -> int:
        return len(self.arrays)

    @property
    def classes(self) -> list[str]:
        """The class names; label k is ``classes[k]``."""
        return self.meta.classes

    @property
    def ids(self) -> list[str]:
        """Where each instance came from (for a prepared panorama: its path under the folder)."""
        return self.arrays.ids

    @property
    def labels(self) -> np.ndarray:
        """(N,) the class index of each instance."""
        return self.arrays.labs

    def thumbnails(self, instances: np.ndarray) -> np.ndarray:
        """(n, n_elev, n_azim, h, w, 3) uint8: the stored thumbnails of a few instances, read
        from the file for them alone (a split's thumbnails can be gigabytes)."""
        if not self.grid.has_views:
            raise file_error(
                self.path,
                f"stores no view thumbnails (/{self.split}/views); prepare it with thumbnails"
                " (lar prepare sun360 --thumbnails SIZE) to draw its episodes",
            )
        return self.grid.load_views(self.split, instances)


def open_data(path: str | Path, split: str = "test") -> Data:
    """The ``split`` of the view-grid file ``path``, opened, checked and read for that split
    alone, as ``lar eval`` reads it (the others are never touched); one line naming the file
    where it is not a good view-grid file."""
    if split not in SPLITS:
        raise LarError(f"unknown split '{split}' (choose from {', '.join(SPLITS)})")
    grid = open_viewgrid(path, splits=(split,))
    return Data(grid.path, split, grid.meta, grid, grid.load_split(split))


@dataclass
class Episodes:
    """What a run's policy did: for each episode, the view it chose at each step and what it
    believed after it.

    ``probabilities[b, t]`` is the class posterior after step t + 1 (it sums to 1);
    ``poses[b, t]`` the (elevation, azimuth) grid index of that step's view, ``poses[b, 0]``
    being the start; ``labels`` the true classes, None where nobody said (a panorama of one's own).
    """

    title: str
    run: Path
    method: str
    seed: int
    classes: list[str]
    grid: GridSpec
    instances: np.ndarray  # (B,) indices into the split looked at (a panorama: 0)
    ids: list[str]  # where each came from (a panorama: its file)
    labels: np.ndarray | None  # (B,)
    probabilities: np.ndarray  # (B, T, C) float32
    poses: np.ndarray  # (B, T, 2) int64
    valid: np.ndarray | None  # (B, n_elev, n_azim): False where a view does not exist; None: all do
    # where the views seen come from: the split looked at (its thumbnails), or a panorama's
    # rendered views (1, n_elev, n_azim, h, w, 3)
    source: Data | np.ndarray

    @property
    def predicted(self) -> np.ndarray:
        """(B, T): the most probable class after each step."""
        return self.probabilities.argmax(axis=-1)

    @property
    def predicted_names(self) -> list[list[str]]:
        """(B, T): the name of the most probable class after each step."""
        return [[self.classes[c] for c in row] for row in self.predicted.tolist()]

    @property
    def angles_deg(self) -> np.ndarray:
        """(B, T, 2): the (elevation, azimuth) of each view in degrees, by the grid's angles."""
        elevations = np.asarray(self.grid.elevations_deg)[self.poses[..., 0]]
        azimuths = np.asarray(self.grid.azimuths_deg)[self.poses[..., 1]]
        return np.stack([elevations, azimuths], axis=-1)

    def seen_views(self) -> np.ndarray:
        """(B, T, h, w, 3) uint8: the view seen at each step, from the data file's thumbnails or
        the panorama's rendered views."""
        grids = self.source.thumbnails(self.instances) if isinstance(self.source, Data) else self.source
        rows = np.arange(len(self.instances))[:, None]
        return grids[rows, self.poses[..., 0], self.poses[..., 1]]


@dataclass
class Run:
    """A finished run, loaded: its method, its config and its agent, ready to look."""

    path: Path
    config: dict[str, Any]  # its config.json: method, data file and sha256, dataset, seed, T, hparams
    method: Method  # the run's own method, or the readout it is read as
    agent: Any  # what the method loads: rollout(...), or a look-around run's complete(...)
    data_path: Path  # the data file it was trained on (its sha256 checked)
    meta: ViewGridMeta  # that file's grid, classes, moves, projection and backbone
    device: str

    @property
    def T(self) -> int:
        """The episode length the run was trained for and is evaluated at."""
        return int(self.config["T"])

    def look(
        self,
        data: Data,
        instances: Sequence[int] | np.ndarray | None = None,
        starts: Sequence[int] | np.ndarray | None = None,
        T: int | None = None,
        greedy: bool = True,
        seed: int = 0,
    ) -> Episodes:
        """The run's policy on ``data``: an episode per instance index of ``instances`` (every
        instance of the split when None) from ``starts``: one pose (elevation, azimuth) for all,
        one per instance, or None for seeded random valid ones, drawn as ``lar show`` draws them
        (so the same instances and seed give its episodes). ``T`` steps, at most the run's own
        (the first steps of its episodes); ``greedy`` takes a learned policy's most likely move
        (as ``lar eval`` and ``lar show`` do), else samples it; ``seed`` seeds the random
        starts and any random or sampled move."""
        self._recognition_only()
        env = self._environment(data)
        chosen = _instance_indices(instances, data)
        probabilities, poses = self._rollout(env, chosen, starts, T, greedy, seed)
        return Episodes(
            title=f"{self.method.name} on {data.meta.dataset} (seed {self.config['seed']})",
            run=self.path,
            method=self.method.name,
            seed=seed,
            classes=data.classes,
            grid=data.meta.grid,
            instances=chosen,
            ids=[data.ids[i] for i in chosen],
            labels=data.labels[chosen],
            probabilities=probabilities,
            poses=poses,
            valid=None if data.arrays.valid is None else data.arrays.valid[chosen],
            source=data,
        )

    def look_at_panorama(
        self,
        image: PanoramaImage,
        start: Sequence[int] | None = None,
        T: int | None = None,
        greedy: bool = True,
        seed: int = 0,
        label: str | None = None,
    ) -> Episodes:
        """One episode on a panorama of one's own (a 2:1 equirectangular file, or its RGB uint8
        pixels), rendered into the run's view grid as its data file was prepared
        (:meth:`panorama_features`). ``start`` is a pose (elevation, azimuth), or None for a
        seeded random one; ``T``, ``greedy`` and ``seed`` as in :meth:`look`; ``label`` is its
        class name where known (a picture then shows each belief right or wrong)."""
        self._recognition_only()
        truth = None if label is None else self._class_index(label)
        name, views, feats = self._render(image)
        meta = replace(self.meta, scenes={})  # nothing is recorded of a scene of one's own
        check_applies(self.method, name, meta)
        arrays = SplitData(feats[None], np.array([0 if truth is None else truth]), [name])
        env = ViewGridEnv(arrays, meta, device=self.device)
        probabilities, poses = self._rollout(env, np.zeros(1, dtype=np.int64), start, T, greedy, seed)
        return Episodes(
            title=f"{self.method.name} on {Path(name).name}",
            run=self.path,
            method=self.method.name,
            seed=seed,
            classes=meta.classes,
            grid=meta.grid,
            instances=np.zeros(1, dtype=np.int64),
            ids=[name],
            labels=None if truth is None else np.array([truth]),
            probabilities=probabilities,
            poses=poses,
            valid=None,
            source=views[None],
        )

    def panorama_features(self, image: PanoramaImage) -> np.ndarray:
        """(n_elev, n_azim, F) float16: a panorama's features as the run's data file holds those
        of its own panoramas: projected on its grid with its field of view and view size, then
        through its backbone (the weights it records, by sha256) in its batches. With a
        weight-free backbone (``hog``) they are the file's to the bit; a CNN run by another
        runtime or precision than the file's may differ in the last bits."""
        return self._render(image)[2]

    # -- the pieces ---------------------------------------------------------------------------------
    def _recognition_only(self) -> None:
        """A look-around run names no class: it has no probabilities or labels to look with."""
        if self.method.task == "completion":
            raise LarError(
                f"run {self.path} is a look-around run ({self.method.name}): it names no class; score it"
                " with evaluate(run, data) and draw it with lar show"
            )

    def _environment(self, data: Data) -> ViewGridEnv:
        """Episodes on ``data`` for this run: one line naming its file where the run cannot read
        it (another grid, moves, feature size or classes than the file it was trained on)."""
        mine, theirs = self.meta, data.meta
        compared = (
            ("pose grid", mine.grid, theirs.grid),
            ("moves", mine.motions.tolist(), theirs.motions.tolist()),
            ("feature dimension", mine.feature_dim, theirs.feature_dim),
            ("classes", mine.classes, theirs.classes),
            ("proprioception axis", mine.proprio_axis, theirs.proprio_axis),
        )
        differ = [name for name, a, b in compared if a != b]
        if differ:
            raise file_error(
                data.path,
                f"its {', '.join(differ)} differ from {self.data_path}'s, which run {self.path} was trained on",
            )
        check_applies(self.method, data.path, data.meta)
        return ViewGridEnv(data.arrays, data.meta, device=self.device)

    def _rollout(
        self,
        env: ViewGridEnv,
        instances: np.ndarray,
        starts: Sequence[int] | np.ndarray | None,
        T: int | None,
        greedy: bool,
        seed: int,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(probabilities (B, T, C), poses (B, T, 2)) of episodes on ``env``; starts not given
        are drawn from the generator the policy then draws from, as ``lar show`` draws them."""
        steps = self._steps(T)
        generator = torch.Generator(device=env.device).manual_seed(seed)
        chosen = torch.as_tensor(instances, dtype=torch.long, device=env.device)
        begin = env.random_starts(chosen, generator) if starts is None else _start_poses(starts, env, chosen)
        with torch.no_grad():
            out = self.agent.rollout(env, chosen, begin, steps, greedy=greedy, generator=generator)
        return out.log_probs.exp().cpu().numpy(), out.poses.cpu().numpy()

    def _steps(self, T: int | None) -> int:
        """``T`` (None: the run's), refused beyond the run's: it was trained for that many steps."""
        steps = self.T if T is None else int(T)
        if not 1 <= steps <= self.T:
            raise LarError(f"T={steps}: run {self.path} looks {self.T} steps; ask for 1..{self.T}")
        return steps

    def _class_index(self, label: str) -> int:
        """The index of class name ``label``; one line listing the run's classes where it is none."""
        if label not in self.meta.classes:
            raise LarError(f"label '{label}' is none of run {self.path}'s classes ({', '.join(self.meta.classes)})")
        return self.meta.classes.index(label)

    def _render(self, image: PanoramaImage) -> tuple[str, np.ndarray, np.ndarray]:
        """(its name, views (n_elev, n_azim, h, w, 3), features (n_elev, n_azim, F) float16) of
        a panorama, made as ``lar prepare sun360`` made the run's data file."""
        extractor = self._extractor  # first: a file of no panoramas is refused before any decoding
        name, pano = _panorama(image)
        meta = self.meta
        views = project_views(pano, meta.grid, meta.fov_deg, meta.view_size)
        batch = int(self._preparation.get("batch_size", PREPARE_BATCH))
        feats = extractor.submit(views.reshape(-1, *views.shape[2:]), batch)()
        return name, views, feats.reshape(*meta.grid.shape, -1).astype(np.float16)

    @cached_property
    def _preparation(self) -> dict[str, Any]:
        """The options the run's data file was prepared with (its provenance ``config``)."""
        recorded = json.loads(self.meta.provenance.get("config", "{}"))
        return recorded if isinstance(recorded, dict) else {}

    @cached_property
    def _extractor(self) -> FeatureExtractor:
        """The backbone the run's data file records, built as ``lar prepare sun360`` built it
        (once per run); its weights checked to be the file's by their sha256."""
        meta, options = self.meta, self._preparation
        if meta.fov_deg <= 0 or min(meta.view_size) <= 0:
            raise file_error(
                self.data_path,
                f"holds no views rendered from panoramas (backbone '{meta.backbone}'), so run {self.path}"
                " cannot look at a panorama",
            )
        extractor = build_extractor(
            meta.backbone,
            options.get("weights"),
            self.device,
            options.get("precision", "auto"),
            int(options.get("seed", 0)),
            quiet=True,
            runtime=options.get("runtime", "auto"),
        )
        if extractor.weights_sha256 != meta.weights_sha256:
            raise file_error(
                self.data_path,
                f"its features come from {meta.backbone} weights of sha256 {meta.weights_sha256[:12] or '(none)'};"
                f" the weights found here have {extractor.weights_sha256[:12] or '(none)'}",
            )
        return extractor


def load_run(
    run_dir: str | Path, device: str = "cpu", method: str | None = None, data: str | Path | None = None
) -> Run:
    """A finished run directory, loaded on ``device`` (checkpoints read with ``weights_only``).
    ``method`` reads it as a readout of its method instead (as ``lar eval --method``: e.g.
    oracle-moves on a random-recurrent run); ``data`` is its data file where that has moved
    (accepted only with the sha256 the run recorded, as ``--data``). One line naming the run or
    the file where it is no finished run, or its data file is gone or changed."""
    run = RunDir(run_dir)
    config = run_config(run)
    reader = method_reading(run, config, method)
    data_path = run_data_path(run, config, data)
    device = resolve_device(device)
    meta = open_viewgrid(data_path, splits=()).meta  # the metadata alone: no split is read
    return Run(run.path, config, reader, reader.load_agent(run, device=device), data_path, meta, device)


@dataclass
class Scores:
    """A run's score after each step 1..T on a split, by the protocol ``lar eval`` scores with."""

    task: str  # "recognition": per_step is accuracy in %; "completion": the look-around error x 1000
    per_step: list[float]
    n_episodes: int


def evaluate(run: Run, data: Data, starts: str | int = "all", greedy: bool = True, seed: int = 0) -> Scores:
    """``run`` scored on ``data`` after every step: accuracy in percent, or for a look-around run
    its completion error x 1000 (lower is better). ``starts`` is "all" (every valid pose of every
    instance: ``lar eval``'s default), "spread" (every 2nd elevation and azimuth) or a number K
    of seeded random starts per instance; ``greedy`` and ``seed`` as ``lar eval``'s --sample and
    --seed. On the run's own file (``open_data(run.data_path)``: its test split) these are the
    numbers ``lar eval`` prints for the run, computed afresh (its cache is neither read nor written)."""
    env = run._environment(data)
    protocol = Protocol(starts=starts, greedy=greedy, seed=seed)
    per_step, n_episodes = score_per_step(
        run.method, run.agent, env, data.path, run.T, protocol, quiet=True, split=data.split
    )
    return Scores(run.method.task, per_step, n_episodes)


def draw(episodes: Episodes, out: str | Path) -> Path:
    """Write ``episodes`` to the PNG ``out`` as ``lar show`` draws its own: a row per episode,
    each step's view beside its place on the pose grid, titled with the label believed after it
    (green when right, red when wrong, black where the truth is unknown); the PNG records the
    run, method, seed and instances. Meant for a few episodes (``lar show`` draws 4)."""
    if episodes.labels is None:
        truths = [pictures.UNLABELLED] * len(episodes.ids)
    else:
        truths = [episodes.classes[c] for c in episodes.labels.tolist()]
    drawn = pictures.Episodes(
        title=episodes.title,
        instances=episodes.instances,
        ids=episodes.ids,
        truths=truths,
        poses=episodes.poses,
        beliefs=episodes.predicted_names,
        views=episodes.seen_views(),
        grid_shape=episodes.grid.shape,
        valid=episodes.valid,
    )
    return pictures.draw(drawn, out, {"run": str(episodes.run), "method": episodes.method, "seed": episodes.seed})


# -- checks of what a caller hands over ------------------------------------------------------------
def _instance_indices(instances: Sequence[int] | np.ndarray | None, data: Data) -> np.ndarray:
    """(B,) int64 instance indices of ``data``: all of them for None; one line where one is not."""
    n = len(data)
    if n == 0:
        raise file_error(data.path, f"/{data.split} holds no instances to look at")
    if instances is None:
        return np.arange(n)
    chosen = np.asarray(instances).reshape(-1)
    if chosen.size == 0 or chosen.dtype.kind not in "iu":
        raise LarError(f"instances must be a non-empty list of instance indices, not {instances!r}")
    bad = chosen[(chosen < 0) | (chosen >= n)]
    if bad.size:
        raise file_error(data.path, f"/{data.split}: instance {int(bad[0])} is outside 0..{n - 1}")
    return chosen.astype(np.int64)


def _start_poses(starts: Sequence[int] | np.ndarray, env: ViewGridEnv, instances: torch.Tensor) -> torch.Tensor:
    """(B, 2) long start poses from one pose for all or one per episode; one line where one lies
    outside the grid or on a view that does not exist."""
    poses = np.asarray(starts)
    if poses.shape == (2,):
        poses = np.repeat(poses[None], len(instances), axis=0)
    if poses.shape != (len(instances), 2) or poses.dtype.kind not in "iu":
        raise LarError(
            f"starts must be one pose (elevation, azimuth) or one per episode ({len(instances)} x 2 whole"
            f" numbers), not {np.asarray(starts).tolist()!r}"
        )
    outside = (poses < 0).any(axis=1) | (poses[:, 0] >= env.n_elev) | (poses[:, 1] >= env.n_azim)
    if outside.any():
        raise LarError(
            f"start {tuple(poses[np.argmax(outside)].tolist())} is outside the {env.n_elev} x {env.n_azim} grid"
            f" (elevation 0..{env.n_elev - 1}, azimuth 0..{env.n_azim - 1})"
        )
    begin = torch.as_tensor(poses, dtype=torch.long, device=env.device)
    if env.valid is not None:
        missing = ~env.valid[instances, begin[:, 0], begin[:, 1]]
        if bool(missing.any()):
            b = int(missing.nonzero()[0])
            raise LarError(f"start {tuple(poses[b].tolist())} of instance {int(instances[b])} is a view it lacks")
    return begin


def _panorama(image: PanoramaImage) -> tuple[str, np.ndarray]:
    """(its name, its RGB uint8 pixels (H, W, 3)) of a panorama file or array; one line where it
    is no 2:1 equirectangular image (decoded as ``lar prepare sun360`` decodes it)."""
    if isinstance(image, np.ndarray):
        if not _is_equirectangular(image):
            raise LarError(
                f"a panorama array must be RGB uint8 of shape (H, 2H, 3), not {image.dtype} {tuple(image.shape)}"
            )
        return "panorama (array)", image
    path = Path(image)
    if not path.is_file():
        raise file_error(path, "no such panorama file")
    try:
        return str(path), load_panorama(path)
    except PanoramaError as exc:
        raise file_error(path, str(exc)) from None


def _is_equirectangular(pixels: np.ndarray) -> bool:
    """RGB uint8 (H, W, 3) with W = 2H, within the tolerance ``lar prepare sun360`` allows."""
    if pixels.dtype != np.uint8 or pixels.ndim != 3 or pixels.shape[2] != 3:
        return False
    return is_two_to_one(*pixels.shape[:2])
