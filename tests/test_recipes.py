"""Recipes (``algos.recipes``): the shipped ones are well formed, a stop condition fires on a log
that meets it and only then, a recipe's stages run in miniature and resume exactly across a
stage boundary, and ``--init-from`` keeps what the policy was trained on (``algos.run``)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil

import numpy as np
import pytest

from algos import recipes
from algos.recipes import Recipe, Stage, StopWhen
from algos.run import RunSpec, prepare_run
from newtoncarry.logging import write_csv
from newtoncarry.mdp.metrics import DISTANCE_RATIO, XY_RMSE, XY_RMSE_MOTIONLESS

POLICIES = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "policies")


def test_every_shipped_recipe_names_only_known_fields_and_every_shipped_policy_has_one():
    for recipe in recipes.RECIPES.values():
        recipes.check_recipe(recipe)  # applies every stage's overrides to the default configs
    shipped = {d for d in os.listdir(POLICIES) if os.path.exists(os.path.join(POLICIES, d, "policy.json"))}
    assert shipped <= set(recipes.RECIPES)



def test_a_committed_recipe_policy_cut_mid_stage_goes_on_at_that_stage():
    """``policies/training/<recipe>`` holds a recipe's newest policy between sittings: one cut
    inside a stage continues that stage for the samples it lacks."""
    training = os.path.join(POLICIES, "training")
    cut = 0
    for name in sorted(os.listdir(training)):
        meta = json.load(open(os.path.join(training, name, "policy.json")))
        info = meta["progress"].get("recipe")
        if info is None or info["complete"]:
            continue
        finished, start, samples = recipes.continuation(recipes.get_recipe(info["name"]), os.path.join(training, name))
        assert start == info["stage_index"] and [r["name"] for r in finished] == [s["name"] for s in info["stages"][:start]]
        assert 0 < samples == meta["progress"]["samples"] < recipes.get_recipe(info["name"]).stages[start].samples
        cut += 1
    if not cut:
        pytest.skip("no committed recipe policy is cut mid-stage")
def test_a_stage_that_names_an_unknown_field_or_a_missing_recipe_is_one_line():
    bad = Recipe("bad", "", robots=(2,), terrain="flat", envs=8,
                 stages=(Stage("a", 10), Stage("b", 10, overrides={"rewards.no_such_term": "1"})))
    with pytest.raises(ValueError, match=r"^recipe bad, stage b: .*no_such_term"):
        recipes.check_recipe(bad)
    with pytest.raises(ValueError, match=r"^--recipe: no recipe 'n9'; known: quickstart, "):
        recipes.get_recipe("n9")
    import scenarios.train as train

    with pytest.raises(SystemExit, match=r"^scenarios.train: --recipe n2_flat: sets the run itself, drop --robots"):
        train.main(["--recipe", "n2_flat", "--robots", "3"])


def _log(rows: int, ratio: float, rmse: float, still: float = 0.65, gaps: int = 0) -> dict:
    """A training log's walking columns: ``gaps`` NaN rows (iterations no episode ended in) first."""
    col = lambda v: [math.nan] * gaps + [v] * rows  # noqa: E731
    return {DISTANCE_RATIO: col(ratio), XY_RMSE: col(rmse), XY_RMSE_MOTIONLESS: col(still)}


def test_a_stop_condition_fires_on_a_log_that_meets_it_and_not_on_one_that_does_not(tmp_path):
    stop = StopWhen(at_least={DISTANCE_RATIO: 0.9}, rmse_share=0.2, window=5)
    assert stop.met(_log(5, ratio=0.95, rmse=0.10))
    assert not stop.met(_log(5, ratio=0.85, rmse=0.10))  # too little distance
    assert not stop.met(_log(5, ratio=0.95, rmse=0.14))  # 0.14 > 0.2 x 0.65
    assert not stop.met(_log(4, ratio=0.95, rmse=0.10))  # fewer rows than the window
    assert not stop.met(_log(0, ratio=0.95, rmse=0.10, gaps=5))  # no episode ended: no data
    late = dataclasses.replace(stop, min_samples=1000)  # a minimum length holds a stage that walks
    assert not late.met(_log(5, ratio=0.95, rmse=0.10), samples=999)
    assert late.met(_log(5, ratio=0.95, rmse=0.10), samples=1000)
    # the median over the window: one bad iteration among five does not hold the stage back
    one_bad = _log(5, ratio=0.95, rmse=0.10)
    one_bad[XY_RMSE][2] = 5.0
    assert stop.met(one_bad)
    # read back from a metrics log as the recipe driver does on --resume
    for name, log, expected in (("meets", _log(6, 0.95, 0.1), True), ("short", _log(6, 0.5, 0.1), False)):
        path = str(tmp_path / f"{name}.csv")
        write_csv(path, ["step", *log], [{"step": i + 1, **{k: v[i] for k, v in log.items()}} for i in range(6)])
        assert stop.met(recipes.stage_columns(path, stop)) is expected


def test_init_from_keeps_the_policys_team_terrain_and_overrides_and_names_what_the_flags_change(tmp_path):
    spec = RunSpec(out=str(tmp_path / "run"), envs=4, init_from=os.path.join(POLICIES, "n4_rough"))
    run = prepare_run(spec)  # nothing is built
    assert run.env_kwargs["robots"] == 4 and run.env_kwargs["terrain"] == "mixed"
    kept = run.env_kwargs["overrides"]
    assert kept["rewards.tracking_sigma"] == "0.1" and kept["rewards.termination"] == "-100"
    assert kept["model.sim.hinge_solref"] == "0.02,1" and run.changes == {}
    changed = prepare_run(RunSpec(out=str(tmp_path / "run2"), envs=4, init_from=spec.init_from, terrain_levels=5,
                                  overrides={"rewards.termination": "-50"}))
    assert changed.env_kwargs["overrides"]["rewards.termination"] == "-50"
    assert changed.env_kwargs["overrides"]["rewards.tracking_sigma"] == "0.1"  # untouched: kept
    assert changed.changes == {"terrain_levels": (None, 5), "rewards.termination": ("-100", "-50")}
    n2 = prepare_run(RunSpec(out=str(tmp_path / "run3"), envs=4, init_from=os.path.join(POLICIES, "n2_flat")))
    assert n2.env_kwargs["overrides"]["model.sim.warmstart"] == "true" and n2.env_kwargs["robots"] == 2
    # a per_robot policy refuses another team size, and the line says how to keep its own
    with pytest.raises(ValueError, match=r"policy for N = 2 robots, this run has --robots 3 \(leave --robots out"):
        prepare_run(RunSpec(out=str(tmp_path / "run4"), envs=4, init_from=os.path.join(POLICIES, "n2_flat"),
                            robots=(3,)))


TINY = {"network.hidden_sizes": "32,32", "network.latent_dim": "8", "network.conv_channels": "4,4",
        "num_steps": "6", "num_minibatches": "2", "update_epochs": "2"}
W, T = 2, 6

MINI = Recipe("mini", "two stages in miniature", robots=(2,), terrain="flat", envs=W, ppo_overrides=TINY,
              stages=(Stage("first", samples=2 * W * T),
                      Stage("second", samples=2 * W * T, overrides={"rewards.termination": "-10"})))


def _params(out):
    from algos.policy_file import load_policy

    import jax

    return [np.asarray(x) for x in jax.tree_util.tree_leaves(load_policy(os.path.join(out, "policy")).params)]


@pytest.mark.slow
def test_a_recipe_runs_its_stages_and_resumes_exactly_across_a_stage_boundary(tmp_path):
    straight = str(tmp_path / "straight")
    state = recipes.train_recipe(MINI, straight, device="cpu", progress_bar=False, checkpoint_every=1)
    assert state["complete"] and [s["ended_by"] for s in state["stages"]] == ["samples", "samples"]
    assert [s["iterations"] for s in state["stages"]] == [2, 2]
    meta = json.load(open(os.path.join(straight, "policy", "policy.json")))
    assert meta["progress"]["recipe"]["stage"] == "second" and meta["progress"]["recipe"]["complete"]
    assert meta["scenario"]["overrides"]["rewards.termination"] == "-10"  # the second stage's change
    assert meta["progress"]["samples_total"] == 4 * W * T  # both stages' samples
    # a budget spent before it starts: every call runs one iteration, so the calls stop inside
    # the first stage, at the boundary (first done, second not begun) and inside the second
    split = str(tmp_path / "split")
    seen = []
    for call in range(4):
        state = recipes.train_recipe(MINI, split, device="cpu", progress_bar=False, checkpoint_every=1,
                                     resume=call > 0, time_budget_s=1e-9)
        seen.append([(s["name"], s["iterations"], s["ended_by"]) for s in state["stages"]])
        if call == 0:  # a policy committed mid-stage (1 of the first stage's 2 iterations)
            shutil.copytree(os.path.join(split, "policy"), tmp_path / "mid")
        if call == 1:  # a policy committed at the boundary, to go on from in another folder
            shutil.copytree(os.path.join(split, "policy"), tmp_path / "committed")
    assert seen[1] == [("first", 2, "samples")]  # stopped at the boundary
    assert state["complete"] and seen[-1] == [("first", 2, "samples"), ("second", 2, "samples")]
    for a, b in zip(_params(straight), _params(split)):
        np.testing.assert_array_equal(a, b)
    # and training moved the parameters: the second stage's policy is not the first's
    first = [np.asarray(x) for x in _params(os.path.join(straight, "stages", "0_first"))]
    assert any(not np.array_equal(a, b) for a, b in zip(first, _params(straight)))
    with pytest.raises(ValueError, match="already holds a run of recipe 'mini'; add --resume"):
        recipes.train_recipe(MINI, straight, device="cpu")
    # a new run from the committed policy goes on at its stage and ends where the straight run did
    cont = str(tmp_path / "continued")
    state = recipes.train_recipe(MINI, cont, device="cpu", progress_bar=False, checkpoint_every=1,
                                 continue_from=str(tmp_path / "committed"))
    assert state["complete"] and [s.get("from_policy", False) for s in state["stages"]] == [True, False]
    assert not os.path.exists(os.path.join(cont, "stages", "0_first"))  # the first stage did not run again
    for a, b in zip(_params(straight), _params(cont)):
        np.testing.assert_array_equal(a, b)
    # from the mid-stage policy: the first stage runs the iteration it lacked and counts both
    state = recipes.train_recipe(MINI, str(tmp_path / "from_mid"), device="cpu", progress_bar=False,
                                 checkpoint_every=1, continue_from=str(tmp_path / "mid"))
    assert state["complete"] and [(s["iterations"], s["samples"]) for s in state["stages"]] == [(2, 2 * W * T)] * 2
    progress = json.load(open(os.path.join(tmp_path / "from_mid", recipes.STAGES_DIR, "0_first", "progress.json")))
    assert progress["iteration"] == 1  # this run trained one iteration of the first stage
    with pytest.raises(ValueError, match="every stage of recipe 'mini' is done there"):
        recipes.train_recipe(MINI, str(tmp_path / "again"), device="cpu", continue_from=os.path.join(straight, "policy"))
    with pytest.raises(ValueError, match="names no recipe, not 'mini'"):
        recipes.train_recipe(MINI, str(tmp_path / "other"), device="cpu",
                             continue_from=os.path.join(POLICIES, "n2_flat"))


@pytest.mark.parametrize("name", ["n2_flat", "decentralized_n4", "set_mixed", "n4_rough"])
def test_every_shipped_recipe_runs_its_stages_on_the_real_team(tmp_path, name):
    """Each stage one iteration of 6 worlds on the CPU: the team, terrain and overrides of every
    stage build and train, so a GPU run does not end at a stage boundary."""
    recipe = recipes.get_recipe(name)
    mini = dataclasses.replace(recipe, stages=tuple(dataclasses.replace(s, samples=1) for s in recipe.stages))
    out = str(tmp_path / name)
    state = recipes.train_recipe(mini, out, envs=6, device="cpu", progress_bar=False, checkpoint_every=1)
    assert state["complete"] and [(s["iterations"], s["ended_by"]) for s in state["stages"]] == \
        [(1, "samples")] * len(recipe.stages)
    meta = json.load(open(os.path.join(out, "policy", "policy.json")))
    assert meta["progress"]["recipe"]["stage"] == recipe.stages[-1].name
    scenario = meta["scenario"]
    assert scenario["terrain"] == ([s.terrain for s in recipe.stages if s.terrain] or [recipe.terrain])[-1]
    expected = dict(recipe.overrides)
    for stage in recipe.stages:  # each stage adds to the earlier ones' changes
        expected.update(stage.overrides)
    assert {k: scenario["overrides"].get(k) for k in expected} == expected


def test_a_policy_cut_mid_stage_continues_that_stage_for_the_samples_it_lacks(tmp_path):
    def policy(samples, stage_index=1):
        done = {"index": 0, "name": "first", "samples": 2 * W * T, "ended_by": "samples"}
        info = {"name": "mini", "stage": MINI.stages[stage_index].name, "stage_index": stage_index,
                "stages": [done], "complete": False}
        folder = tmp_path / f"p{samples}"
        folder.mkdir()
        (folder / "policy.json").write_text(json.dumps({"progress": {"samples": samples, "iteration": 1,
                                                                     "recipe": info}}))
        return str(folder)

    finished, start, samples = recipes.continuation(MINI, policy(W * T))
    assert [r["name"] for r in finished] == ["first"] and finished[0]["from_policy"]
    assert (start, samples) == (1, W * T)  # half of the second stage done: the other half to go
    with pytest.raises(ValueError, match="every stage of recipe 'mini' is done there"):
        recipes.continuation(MINI, policy(2 * W * T))  # its samples cover the stage, unmarked
    with pytest.raises(ValueError, match="no policy.json there"):
        recipes.continuation(MINI, str(tmp_path / "none"))


def test_a_minimum_length_holds_a_stop_that_is_met_from_the_first_iteration(tmp_path):
    """The stop's bound holds at every iteration (a learning rate >= 0); ``min_samples`` of three
    iterations ends the stage at its third, counting what a continued policy already had."""
    always = StopWhen(at_least={"train/learning_rate": 0.0}, window=1, min_samples=3 * W * T)
    recipe = dataclasses.replace(MINI, stages=(Stage("only", samples=5 * W * T, stop=always),))
    state = recipes.train_recipe(recipe, str(tmp_path / "a"), device="cpu", progress_bar=False, checkpoint_every=1)
    assert [(s["iterations"], s["ended_by"]) for s in state["stages"]] == [(3, "stop")]
    # cut after its first iteration (a spent budget), then continued from that policy elsewhere
    recipes.train_recipe(recipe, str(tmp_path / "b"), device="cpu", progress_bar=False, checkpoint_every=1,
                         time_budget_s=1e-9)
    state = recipes.train_recipe(recipe, str(tmp_path / "c"), device="cpu", progress_bar=False, checkpoint_every=1,
                                 continue_from=str(tmp_path / "b" / "policy"))
    assert [(s["iterations"], s["ended_by"]) for s in state["stages"]] == [(3, "stop")]
    progress = json.load(open(tmp_path / "c" / recipes.STAGES_DIR / "0_only" / "progress.json"))
    assert progress["iteration"] == 2  # this run trained the two iterations the minimum still asked


def test_a_run_ends_by_naming_its_minutes_of_iterations_beside_its_minutes_in_all(tmp_path):
    from scenarios.train import summary

    calls = [{"train_loop_s": 120.0}, {"train_loop_s": None}, {"train_loop_s": 60.0}]  # a call of an old file has none
    (tmp_path / "policy.json").write_text(json.dumps({"progress": {"samples_total": 3e6, "wall_s_total": 600.0,
                                                                  "calls": calls}}))
    first, play, _ = summary(str(tmp_path)).splitlines()
    assert first == f"wrote {tmp_path} (3.00 M samples; 3.0 min of training iterations, 10.0 in all)"
    assert play.startswith(f"next: python -m scenarios.play --policy {tmp_path}")
