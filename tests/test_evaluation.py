"""The test protocol and cached evaluation: episodes, accuracy per step, readouts, cache keys."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from lar_cli.core.errors import LarError
from lar_cli.core.runs import RunDir
from lar_cli.data.viewgrid import open_viewgrid
from lar_cli.env import ViewGridEnv
from lar_cli.evaluation import Protocol, evaluate_run, evaluate_runs, find_runs, parse_starts
from lar_cli.evaluation.protocol import accuracy_per_step, episodes
from lar_cli.methods.base import Rollout
from tests.conftest import run_cli
from tests.evalkit import (
    N_AZIM,
    N_ELEV,
    expected_template_accuracy,
    make_run,
    toy_grid,
)


def _env(path):
    grid = open_viewgrid(path)
    return ViewGridEnv(grid.load_split("test"), grid.meta)


def test_start_sets_cover_the_grid_and_skip_missing_views(tmp_path):
    env = _env(toy_grid(tmp_path / "g.h5", with_valid=True))
    gen = torch.Generator().manual_seed(0)
    inst, starts = episodes(env, Protocol("all"), gen)
    assert len(inst) == int(env.valid.sum())  # every existing view once, no missing one
    assert bool(env.valid[inst, starts[:, 0], starts[:, 1]].all())
    inst, starts = episodes(env, Protocol("spread"), gen)
    assert set(map(tuple, starts.tolist())) <= {(0, 0), (0, 2), (2, 0), (2, 2)}
    inst, starts = episodes(env, Protocol(5), gen)
    assert torch.bincount(inst).tolist() == [5] * env.n_instances
    again = episodes(env, Protocol(5), torch.Generator().manual_seed(0))[1]
    assert torch.equal(starts, again) and bool(env.valid[inst, starts[:, 0], starts[:, 1]].all())


@pytest.mark.parametrize("with_valid", [False, True])
def test_accuracy_per_step_matches_hand_count(tmp_path, toy_methods, with_valid):
    data = toy_grid(tmp_path / "g.h5", seed=3, with_valid=with_valid)
    run = make_run(tmp_path / "run", data, "template", seed=1)  # odd seed: walks left
    record = evaluate_run(run, steps=(1, 3, 7))
    assert record["per_step"] == pytest.approx(expected_template_accuracy(data, -1, 3))
    assert record["per_step"][0] < record["per_step"][2]  # more views, more often right
    assert record["at_steps"] == {"1": record["per_step"][0], "3": record["per_step"][2]}  # 7 > T
    spread = evaluate_run(run, starts="spread")
    starts = np.array([(e, a) for e in range(0, N_ELEV, 2) for a in range(0, N_AZIM, 2)])
    assert spread["per_step"] == pytest.approx(expected_template_accuracy(data, -1, 3, starts))


def test_small_chunks_give_the_same_answer(tmp_path, toy_methods):
    data = toy_grid(tmp_path / "g.h5", with_valid=True)
    run = make_run(tmp_path / "run", data, "template")
    agent = toy_methods["template"]().load_agent(RunDir(run))
    env = _env(data)
    whole, n = accuracy_per_step(agent, env, 3, Protocol("all"))
    chunked, n2 = accuracy_per_step(agent, env, 3, Protocol("all", chunk=7))
    assert whole == pytest.approx(chunked) and n == n2


def test_chance_reads_the_majority_rate(tmp_path):
    data = toy_grid(tmp_path / "g.h5", n_test=10)
    run = make_run(tmp_path / "run", data, "chance")
    grid = open_viewgrid(data)
    majority = np.bincount(grid.load_split("train").labs).argmax()
    rate = 100.0 * np.mean(grid.load_split("test").labs == majority)
    assert evaluate_run(run)["per_step"] == pytest.approx([rate] * 3)


def test_cache_is_reused_and_invalidated(tmp_path, toy_methods):
    data = toy_grid(tmp_path / "g.h5")
    run = make_run(tmp_path / "run", data, "template")
    first = evaluate_run(run)
    cache = run / "eval.json"
    stored = json.loads(cache.read_text())
    stored["per_step"] = [1.0, 2.0, 3.0]  # a tampered cache is returned as long as the key holds
    cache.write_text(json.dumps(stored))
    assert evaluate_run(run)["per_step"] == [1.0, 2.0, 3.0]
    assert evaluate_run(run, starts=2)["per_step"] != [1.0, 2.0, 3.0]  # new protocol: evaluated
    cache.write_text(json.dumps(stored | {"key": first["key"]}))
    state = RunDir(run).load_checkpoint("best")
    RunDir(run).save_checkpoint("best", state | {"direction": torch.tensor(-1)})  # "retrained"
    assert evaluate_run(run)["per_step"] == pytest.approx(expected_template_accuracy(data, -1, 3))


def test_records_name_their_data_file_even_from_caches_written_before_they_did(tmp_path, toy_methods):
    data = toy_grid(tmp_path / "hog2.h5")
    run = make_run(tmp_path / "run", data, "template")
    digest = RunDir(run).read_config()["data_sha256"]
    assert evaluate_run(run)["data_sha256"] == digest
    cache = run / "eval.json"
    stored = json.loads(cache.read_text())
    assert stored["data_sha256"] == digest
    del stored["data_sha256"]  # as lar wrote it before records held it
    cache.write_text(json.dumps(stored))
    record = evaluate_run(run)
    assert (record["data_sha256"], record["data_file"]) == (digest, "hog2.h5")
    assert "data_sha256" not in json.loads(cache.read_text())  # the old cache was read, not evaluated afresh


def test_readout_rows_come_with_their_parent_run(tmp_path, toy_methods):
    data = toy_grid(tmp_path / "g.h5")
    make_run(tmp_path / "runs" / "a", data, "template")
    make_run(tmp_path / "runs" / "b", data, "chance")
    records = evaluate_runs([tmp_path / "runs"])
    assert sorted(r["method"] for r in records) == ["chance", "template", "template-first"]
    first = next(r for r in records if r["method"] == "template-first")
    assert first["run_method"] == "template" and (tmp_path / "runs" / "a" / "eval-template-first.json").is_file()
    full = next(r for r in records if r["method"] == "template")
    assert first["per_step"] == pytest.approx([full["per_step"][0]] * 3)
    with pytest.raises(LarError, match="cannot read"):
        evaluate_run(tmp_path / "runs" / "b", method="template-first")


def test_agents_that_break_the_contract_are_refused(tmp_path):
    env = _env(toy_grid(tmp_path / "g.h5", with_valid=True))

    class Wanderer:  # walks onto views that do not exist
        def rollout(self, env, instances, starts, T, greedy=True, generator=None):
            poses = torch.cat(
                [starts[:, None], torch.zeros(len(starts), T - 1, 2, dtype=torch.long) + torch.tensor([1, 3])], 1
            )
            missing = ~env.valid[instances, 1, 3]
            assert bool(missing.any())
            return Rollout(torch.zeros(len(starts), T, env.n_classes), poses)

    class Short:
        def rollout(self, env, instances, starts, T, greedy=True, generator=None):
            return Rollout(torch.zeros(len(starts), T - 1, env.n_classes), starts[:, None].expand(-1, T, 2))

    with pytest.raises(LarError, match="visited .* views that do not exist"):
        accuracy_per_step(Wanderer(), env, 3, Protocol("all"), "wanderer")
    with pytest.raises(LarError, match="broke the rollout contract"):
        accuracy_per_step(Short(), env, 3, Protocol("all"), "short")


def test_bad_runs_and_options_give_one_line_errors(tmp_path, toy_methods):
    data = toy_grid(tmp_path / "g.h5")
    run = make_run(tmp_path / "run", data, "template")
    (run / "finished.json").unlink()
    with pytest.raises(LarError, match="not finished"):
        evaluate_run(run)
    with pytest.raises(LarError, match="not a run directory"):
        find_runs([tmp_path / "g.h5"])
    with pytest.raises(LarError, match="--starts"):
        parse_starts("some")
    with pytest.raises(LarError, match="at least 1 start"):
        parse_starts("0")  # caught when the option is read, not after lar reproduce has trained
    assert parse_starts("spread") == "spread" and parse_starts("7") == 7
    other = make_run(tmp_path / "run2", data, "chance")
    toy_grid(data, seed=9)  # the data file is rewritten after training
    result = run_cli("eval", other, expect=2)
    assert "changed since run" in result.output and "Traceback" not in result.output
    assert "--steps" in run_cli("eval", other, "--steps", "2,x", expect=2).output


def test_sampling_reaches_the_agent_and_the_seed_fixes_random_draws(tmp_path):
    env = _env(toy_grid(tmp_path / "g.h5"))
    seen = []

    class Guesser:  # answers at random from the evaluation's generator
        def rollout(self, env, instances, starts, T, greedy=True, generator=None):
            seen.append(greedy)
            log_probs = torch.rand((len(starts), T, env.n_classes), generator=generator).log()
            return Rollout(log_probs, starts[:, None].expand(-1, T, 2).clone())

    a = accuracy_per_step(Guesser(), env, 3, Protocol("all", greedy=False, seed=5))[0]
    assert seen == [False]
    assert accuracy_per_step(Guesser(), env, 3, Protocol("all", greedy=False, seed=5))[0] == a
    assert accuracy_per_step(Guesser(), env, 3, Protocol("all", greedy=False, seed=6))[0] != a


def test_runs_linked_into_a_study_folder_are_found_each_once_and_a_link_loop_ends(tmp_path, toy_methods):
    """A study links runs made elsewhere (docs/training.md's commands do); skipping the links
    would drop rows from the table without a word."""
    data = toy_grid(tmp_path / "g.h5")
    made = [make_run(tmp_path / "elsewhere" / f"seed{s}", data, "template", s) for s in (0, 1)]
    study = tmp_path / "study" / "variant"
    study.mkdir(parents=True)
    (study / "seed0").symlink_to(made[0], target_is_directory=True)
    (study / "seed1").symlink_to(made[1], target_is_directory=True)
    (study / "again").symlink_to(made[1], target_is_directory=True)  # one run under two names
    (study / "loop").symlink_to(tmp_path / "study", target_is_directory=True)
    found = find_runs([tmp_path / "study"])
    assert sorted(p.resolve() for p in found) == sorted(p.resolve() for p in made)
    assert find_runs([tmp_path / "study", made[0]]) == found  # a run given twice is one run
