"""Test helpers for evaluation, tables, pictures and reproduce: toy view grids, finished runs
made without the training driver, and a tiny test-only method whose accuracy can be worked out
by hand.

The toy grid has 3 classes and 3-d features: a view is either *informative* (the one-hot vector
of the instance's class) or blank (zeros). The "template" agent sums template scores over the
views it has seen and steps one azimuth per move (right for even seeds, left for odd ones; it
stays put where the next view is missing). So its belief after t steps is right exactly when one
of the first t views was informative, or when the class is 0 (all-zero scores: arg-max picks 0).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from lar_cli.core.provenance import sha256_file
from lar_cli.core.runs import RunDir
from lar_cli.data.motions import axis_motions
from lar_cli.data.viewgrid import GridSpec, SplitData, ViewGridMeta, write_viewgrid
from lar_cli.env import ViewGridEnv
from lar_cli.methods import registry
from lar_cli.methods.base import Group, Method, Rollout
from lar_cli.training.configs import Config
from lar_cli.training.context import TrainContext

N_ELEV, N_AZIM, CLASSES = 3, 4, ["apple", "bear", "cup"]


def toy_split(rng: np.random.Generator, n: int, with_valid: bool, with_views: bool) -> SplitData:
    labs = np.arange(n) % len(CLASSES)
    rng.shuffle(labs)
    informative = rng.random((n, N_ELEV, N_AZIM)) < 0.3
    feats = np.zeros((n, N_ELEV, N_AZIM, len(CLASSES)), dtype=np.float16)
    feats[informative] = np.eye(len(CLASSES), dtype=np.float16)[
        np.broadcast_to(labs[:, None, None], informative.shape)[informative]
    ]
    valid = None
    if with_valid:
        valid = rng.random((n, N_ELEV, N_AZIM)) < 0.75
        valid[:, 0, 0] = True  # every instance keeps at least one view
        feats[~valid] = 0
    views = None
    if with_views:
        views = rng.integers(0, 255, size=(n, N_ELEV, N_AZIM, 8, 10, 3), dtype=np.uint8)
    return SplitData(feats, labs.astype(np.int64), [f"obj{i}" for i in range(n)], valid, views)


def toy_grid(
    path: Path,
    seed: int = 0,
    n_test: int = 9,
    with_valid: bool = False,
    with_views: bool = False,
    dataset: str = "toy",
    T: int = 3,
) -> Path:
    """Write a toy view grid (train 12, val 3, test ``n_test``) and return its path."""
    rng = np.random.default_rng(seed)
    meta = ViewGridMeta(
        dataset=dataset,
        grid=GridSpec((-30.0, 0.0, 30.0), (0.0, 90.0, 180.0, 270.0), False, True),
        classes=CLASSES,
        feature_dim=len(CLASSES),
        motions=axis_motions(1),  # (0,-1), (0,0), (0,1)
        default_T=T,
        proprio_axis="elevation",
    )
    splits = {
        name: toy_split(rng, n, with_valid, with_views) for name, n in (("train", 12), ("val", 3), ("test", n_test))
    }
    write_viewgrid(path, meta, splits)
    return path


class TemplateAgent:
    """Sums per-class template scores over the views seen; walks one azimuth a step."""

    def __init__(self, templates: torch.Tensor, direction: int):
        self.templates, self.direction = templates, direction

    def rollout(self, env: ViewGridEnv, instances, starts, T, greedy=True, generator=None) -> Rollout:
        moves = env.motions.tolist()
        forward, stay = moves.index([0, self.direction]), moves.index([0, 0])
        scores = torch.zeros((len(instances), env.n_classes))
        log_probs, cells, cell = [], [], env.cell(starts)
        for t in range(T):
            if t:
                allowed = env.move_mask_cells(instances, cell)[:, forward]
                choice = torch.where(allowed, forward, stay)
                cell = env.move_cells(cell, choice)
            scores = scores + env.observe_cells(instances, cell) @ self.templates.T
            log_probs.append(torch.log_softmax(scores * 5.0, dim=1))
            cells.append(cell)
        return Rollout(torch.stack(log_probs, 1), env.pose(torch.stack(cells, 1)))


class FirstViewAgent:
    """A readout of a template run: keeps the belief of the first view for every step."""

    def __init__(self, inner: TemplateAgent):
        self.inner = inner

    def rollout(self, env, instances, starts, T, greedy=True, generator=None) -> Rollout:
        out = self.inner.rollout(env, instances, starts, T, greedy, generator)
        return Rollout(out.log_probs[:, :1].expand_as(out.log_probs).clone(), out.poses)


class Template(Method):
    name = "template"
    label = "Template (test)"
    group = Group.OURS
    config_class = Config

    def train(self, context: TrainContext) -> None:
        feats = torch.from_numpy(context.train.feats.astype(np.float32)).sum(dim=(1, 2))
        labs = torch.from_numpy(context.train.labs)
        templates = torch.stack([feats[labs == c].mean(0) for c in range(len(context.meta.classes))])
        state = {
            "templates": templates / templates.norm(dim=1, keepdim=True),
            "direction": torch.tensor(1 if context.seed % 2 == 0 else -1),
        }
        context.run.save_checkpoint("best", state)

    def load_agent(self, run: RunDir, device: str = "cpu") -> TemplateAgent:
        state = run.load_checkpoint("best")
        return TemplateAgent(state["templates"], int(state["direction"]))


class TemplateFirst(Method):
    name = "template-first"
    label = "Template first view (test)"
    group = Group.OURS
    readout_of = "template"
    config_class = Config

    def load_agent(self, run: RunDir, device: str = "cpu") -> FirstViewAgent:
        return FirstViewAgent(Template().load_agent(run, device))


TEST_METHODS = {cls.name: cls for cls in (Template, TemplateFirst)}


@pytest.fixture
def toy_methods(monkeypatch):
    """For one test, a registry of chance and the test-only methods (the real one is restored after).

    Isolating the registry keeps these tests about evaluation and scheduling, whatever methods
    the package registers.
    """
    isolated = {"chance": registry._REGISTRY["chance"], **TEST_METHODS}
    monkeypatch.setattr(registry, "_REGISTRY", isolated)
    return TEST_METHODS


def method_class(name: str) -> type[Method]:
    """A test-only method or a registered one (subprocess workers lack the fixture)."""
    return TEST_METHODS.get(name) or type(registry.get_method(name))


def make_run(run_dir: Path, data: Path, method: str, seed: int = 0, T: int | None = None) -> Path:
    """A finished run made the way the training driver will make one (config, train, finished)."""
    from lar_cli.data.viewgrid import open_viewgrid

    grid = open_viewgrid(data)
    T = T or grid.meta.default_T
    run = RunDir(run_dir)
    impl = method_class(method)()
    config = impl.config_class.for_kind("sun360")
    run.write_config(
        {
            "method": method,
            "data": str(Path(data).resolve()),
            "data_sha256": sha256_file(data),
            "dataset": grid.meta.dataset,
            "kind": "sun360",
            "seed": seed,
            "T": T,
            "hparams": config.to_dict(),
            "lar_version": "test",
        }
    )
    context = TrainContext(run, grid.meta, grid.load_split("train"), grid.load_split("val"), config, seed, T)
    impl.train(context)
    run.mark_finished({"seconds": 0})
    return Path(run_dir)


def expected_template_accuracy(data: Path, direction: int, T: int, starts: np.ndarray | None = None) -> list[float]:
    """Accuracy (%) after each step worked out from the toy grid's construction (see the module
    docstring), from every valid start, or from the (S, 2) ``starts`` given."""
    from lar_cli.data.viewgrid import open_viewgrid

    test = open_viewgrid(data).load_split("test")
    valid = np.ones(test.feats.shape[:3], bool) if test.valid is None else test.valid
    informative = test.feats.astype(np.float32).sum(-1) > 0
    poses = starts if starts is not None else [(e, a) for e in range(N_ELEV) for a in range(N_AZIM)]
    correct, episodes = np.zeros(T), 0
    for i, label in enumerate(test.labs):
        for e, a in poses:
            if not valid[i, e, a]:
                continue
            episodes += 1
            seen = False
            for t in range(T):
                if t and valid[i, e, (a + direction) % N_AZIM]:
                    a = (a + direction) % N_AZIM
                seen = seen or bool(informative[i, e, a])
                correct[t] += seen or label == 0
    return list(correct * 100.0 / episodes)


def stand_in_trainer(job) -> None:
    """A trainer for reproduce tests, used in place of lar_cli.training.train_run (picklable, so
    it also runs in worker processes): makes the finished run and notes who trained it."""
    import json
    import os

    if job.method == "broken":
        raise RuntimeError("stand-in failure\nthe last line names the problem")
    make_run(job.run_dir, job.data, job.method, job.seed, job.T)
    note = {"pid": os.getpid(), "threads": torch.get_num_threads()}
    (Path(job.run_dir) / "trained-by.json").write_text(json.dumps(note))
