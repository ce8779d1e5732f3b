"""Training recipes as data: each shipped policy is one :class:`Recipe`, a team, an architecture, a
world count and PPO settings, and a list of :class:`Stage` s, each with its overrides, its length
in samples and an optional stop condition on the training log's walking metrics.

    python -m scenarios.train --recipe n4_rough --out runs/n4_rough

runs every stage from scratch; stage k > 0 starts from stage k - 1's policy (``init_from``: its
parameters, normalizer, scenario and last learning rate, a fresh optimizer and fresh episodes), so
a stage changes only what it names. The recipe folder holds ``recipe.json`` (the stages done, with
their samples and seconds), one run folder per stage under ``stages/`` and ``policy/``, the newest
stage's policy, whose ``policy.json`` names the recipe and the stage reached. Why each recipe's
numbers are what they are: ``docs/results/README.md``, "Recipes".
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Mapping, Optional

from newtoncarry.mdp.metrics import DISTANCE_RATIO, XY_RMSE, XY_RMSE_MOTIONLESS

RECIPE_FILE = "recipe.json"
STAGES_DIR = "stages"


@dataclasses.dataclass(frozen=True)
class StopWhen:
    """A stage ends early once the median of each named training-log metric over the last
    ``window`` iterations passes its bound (NaNs left out; iterations before any episode ended
    have none). ``at_least`` / ``at_most``: ``{metric: bound}``; ``rmse_share``: the xy RMSE at
    most this fraction of the motionless team's on the same commands; ``min_samples``: not before
    the stage has this many (the log cannot see the falls of an evaluation's first steps)."""

    at_least: Mapping[str, float] = dataclasses.field(default_factory=dict)
    at_most: Mapping[str, float] = dataclasses.field(default_factory=dict)
    rmse_share: Optional[float] = None
    window: int = 15
    min_samples: int = 0

    def metrics(self) -> list[str]:
        extra = [XY_RMSE, XY_RMSE_MOTIONLESS] if self.rmse_share is not None else []
        return list(dict.fromkeys([*self.at_least, *self.at_most, *extra]))

    def met(self, columns: Mapping[str, list[float]], samples: int = 0) -> bool:
        """Whether the last ``window`` rows of ``columns`` (``{metric: per-iteration values}``,
        oldest first) meet every bound, after ``samples`` of the stage."""
        import numpy as np

        if samples < self.min_samples:
            return False

        def median(name):
            values = np.asarray(columns.get(name, [])[-self.window:], dtype=float)
            if len(values) < self.window or not np.isfinite(values).any():
                return math.nan
            return float(np.nanmedian(values))

        checks = [median(k) >= v for k, v in self.at_least.items()]
        checks += [median(k) <= v for k, v in self.at_most.items()]
        if self.rmse_share is not None:
            checks.append(median(XY_RMSE) <= self.rmse_share * median(XY_RMSE_MOTIONLESS))
        return bool(checks) and all(checks)  # a NaN median compares False


@dataclasses.dataclass(frozen=True)
class Stage:
    """One stage: ``samples`` at most (rounded up to whole iterations), ended sooner by ``stop``.
    ``robots`` / ``terrain`` change the team or terrain from this stage on; ``overrides`` and
    ``ppo_overrides`` (dotted ``EnvConfig`` / ``PPOConfig`` paths) add to the earlier stages'."""

    name: str
    samples: int
    overrides: Mapping[str, str] = dataclasses.field(default_factory=dict)
    ppo_overrides: Mapping[str, str] = dataclasses.field(default_factory=dict)
    robots: Optional[tuple[int, ...]] = None
    terrain: Optional[str] = None
    stop: Optional[StopWhen] = None


@dataclasses.dataclass(frozen=True)
class Recipe:
    """A shipped policy's whole training: the first stage's team, terrain and arch, the PPO
    settings and env changes of every stage, and the stages in order."""

    name: str
    summary: str
    robots: tuple[int, ...]
    terrain: str
    envs: int
    stages: tuple[Stage, ...]
    policy_arch: str = "per_robot"
    overrides: Mapping[str, str] = dataclasses.field(default_factory=dict)
    ppo_overrides: Mapping[str, str] = dataclasses.field(default_factory=dict)
    bar: str = ""
    """The bar a retrained policy must pass to replace the shipped one (``eval.walking``)."""


WALKS = StopWhen(at_least={DISTANCE_RATIO: 0.9}, rmse_share=0.2)
"""Walks as a shipped flat policy does: 90 % of the commanded distance, xy RMSE a fifth of a
motionless team's (0.13 of 0.65 m/s)."""

WALKS_NOT_BEFORE_32M = dataclasses.replace(WALKS, min_samples=32_000_000)
"""WALKS, not before 32 M samples: stopped at 24.6 M, the n2_flat recipe's policy kept fewer teams
up than the shipped one (docs/results/recipes_from_scratch); 32 M is the goal's 4 minutes alone on
a card at its 135-150 k samples/s."""

WALKS_AS_THE_BAR = dataclasses.replace(WALKS, rmse_share=0.15)
"""WALKS with the xy RMSE at most 0.15 of a motionless team's (0.10 of 0.65 m/s, the bar's): at
0.2 the decentralized_n4 recipe's policy tracked 0.106 m/s in evaluation."""

WIDE_PAYLOAD = {"randomization.payload_mass_range": "5,45"}

RECIPES: dict[str, Recipe] = {r.name: r for r in (
    Recipe(
        name="quickstart",
        summary="N = 2 on flat ground, 32 teams, 10 s episodes: the CPU main job (its walking metrics move in "
                "minutes; it does not learn to walk on a CPU)",
        robots=(2,), terrain="flat", envs=32,
        overrides={"episode_length": "10"},
        stages=(Stage("flat", samples=32 * 24 * 60),),
    ),
    Recipe(
        name="n2_flat",
        summary="N = 2 on flat ground, full randomization (policies/n2_flat)",
        robots=(2,), terrain="flat", envs=2048,
        stages=(Stage("flat", samples=60_000_000, stop=WALKS_NOT_BEFORE_32M),),
        bar="eval.walking on 256 worlds: xy RMSE <= 0.105 m/s, distance ratio >= 0.91, survival >= 0.99",
    ),
    Recipe(
        name="decentralized_n4",
        summary="N = 4 on flat ground, each robot's actor on its own observations, payload 5-45 kg",
        robots=(4,), terrain="flat", envs=2048, policy_arch="decentralized", overrides=WIDE_PAYLOAD,
        stages=(Stage("flat", samples=40_000_000, stop=WALKS_AS_THE_BAR),),
        bar="eval.walking on 256 worlds: xy RMSE <= 0.10 m/s, distance ratio >= 0.95, survival >= 0.99",
    ),
    Recipe(
        name="set_mixed",
        summary="one set policy for N = 2..6, trained on 2, 4 and 6 on flat ground, payload 5-45 kg",
        robots=(2, 4, 6), terrain="flat", envs=3072, policy_arch="set", overrides=WIDE_PAYLOAD,
        stages=(Stage("flat", samples=70_000_000, stop=WALKS),),
        bar="eval.walking at N = 2, 4, 6 and held-out 3, 5: xy RMSE <= 0.13 / 0.16 m/s, survival >= 0.94",
    ),
    Recipe(
        name="n4_rough",
        summary="N = 4 on the paper's mixed terrain (flat, 10 cm rough cells, stairs), from a flat start",
        robots=(4,), terrain="flat", envs=2048,
        stages=(
            # walk first: on the terrain from scratch the teams stand (docs/results, n4_rough)
            Stage("flat", samples=40_000_000, stop=StopWhen(at_least={DISTANCE_RATIO: 0.85}, rmse_share=0.3)),
            Stage("terrain_low", samples=35_000_000, terrain="mixed",
                  overrides={"curriculum.initial_max_level": "5", "model.terrain.column_weights": "1,3,1,1",
                             "model.sim.mujoco.warmstart": "false"}),
            # on rows 0-9 the bar moved in the first 12 M samples and stood still for 41 M more (runs 5-7)
            Stage("terrain_high", samples=20_000_000, overrides={"curriculum.initial_max_level": "9"}),
            # a sharper tracking reward and a fall penalty took the line past the bar (12.9 + 13.4 M, runs 9-10)
            Stage("sharpen", samples=25_000_000,
                  overrides={"rewards.tracking_sigma": "0.1", "rewards.termination": "-100",
                             "curriculum.initial_min_level": "5"}),
        ),
        bar="eval.walking on the 10 cm cells, 512 worlds, seeds 0 and 1: xy RMSE <= 0.2 m/s, yaw <= 0.15 rad/s, "
            "survival >= 0.95",
    ),
)}


def get_recipe(name: str) -> Recipe:
    """The recipe called ``name`` (``ValueError`` naming the known ones otherwise)."""
    if name not in RECIPES:
        raise ValueError(f"--recipe: no recipe {name!r}; known: {', '.join(RECIPES)}")
    return RECIPES[name]


def stage_dir(out: str, index: int, stage: Stage) -> str:
    return os.path.join(out, STAGES_DIR, f"{index}_{stage.name}")


def check_recipe(recipe: Recipe) -> None:
    """``ValueError`` for a recipe whose overrides name an unknown field or value: every stage's
    accumulated environment and PPO changes are applied to the default configs."""
    from algos.ppo_config import resolve_ppo_config
    from newtoncarry.config import EnvConfig
    from newtoncarry.overrides import apply_overrides

    env, ppo = dict(recipe.overrides), dict(recipe.ppo_overrides)
    for stage in recipe.stages:
        env.update(stage.overrides)
        ppo.update(stage.ppo_overrides)
        try:
            apply_overrides(EnvConfig(), env)
            resolve_ppo_config(recipe.envs, "per_robot", ppo)
        except ValueError as e:
            raise ValueError(f"recipe {recipe.name}, stage {stage.name}: {e}") from None
        if stage.samples < 1:
            raise ValueError(f"recipe {recipe.name}, stage {stage.name}: samples must be >= 1, got {stage.samples}")


def load_state(out: str) -> dict:
    path = os.path.join(out, RECIPE_FILE)
    if not os.path.exists(path):
        return {}
    with open(path) as f:
        return json.load(f)


def save_state(out: str, state: dict) -> None:
    """``recipe.json`` (written by process 0 alone in a distributed run)."""
    from algos.checkpoint import atomic_write
    from algos.distributed import is_lead

    if not is_lead():
        return
    os.makedirs(out, exist_ok=True)
    atomic_write(os.path.join(out, RECIPE_FILE), json.dumps(state, indent=1).encode())


def stage_columns(metrics_csv: str, stop: StopWhen) -> dict[str, list[float]]:
    """The stop condition's metrics from a stage's log so far (empty without one)."""
    from newtoncarry.logging import read_columns

    if not os.path.exists(metrics_csv):
        return {k: [] for k in stop.metrics()}
    return read_columns(metrics_csv, stop.metrics())


def _stage_record(k: int, stage: Stage, folder: str, before: dict, ended_by: Optional[str],
                  carried: tuple[int, int] = (0, 0)) -> dict:
    """What ``recipe.json`` and ``policy.json`` keep of a stage: its samples and seconds (this
    stage's run, from its ``progress.json``, plus ``carried``: the (iterations, samples) a
    continued stage had in the policy it went on from), and what ended it (``None``: not yet)."""
    from algos.run import PROGRESS_FILE

    with open(os.path.join(folder, PROGRESS_FILE)) as f:
        progress = json.load(f)
    loop = _loop_seconds(folder)
    return {"index": k, "name": stage.name, "folder": folder, "iterations": int(progress["iteration"]) + carried[0],
            "samples": int(progress["samples"]) + carried[1],
            "wall_s": round(progress["wall_s_total"] - before.get("wall_s_total", 0.0), 1),
            "train_loop_s": round(loop - before.get("train_loop_s", 0.0), 1), "ended_by": ended_by,
            "wall_s_total": progress["wall_s_total"], "train_loop_s_total": round(loop, 1)}


def _stop_callback(stop: Optional[StopWhen], columns: dict, carried_iterations: int, per_iteration: int):
    """``stop_when`` for the runner, appending each iteration's metrics to ``columns`` (the
    stage's log so far); the stage's samples are its rows and ``carried_iterations``."""
    if stop is None:
        return None, lambda: False
    fired = []

    def stop_when(metrics: dict) -> bool:
        for k in columns:
            columns[k].append(metrics.get(k, math.nan))
        rows = len(next(iter(columns.values()), []))
        if stop.met(columns, (carried_iterations + rows) * per_iteration):
            fired.append(True)
        return bool(fired)

    return stop_when, lambda: bool(fired)


def train_recipe(recipe: Recipe, out: str, *, envs: Optional[int] = None, seed: int = 0, resume: bool = False,
                 overrides: Optional[Mapping[str, str]] = None, ppo_overrides: Optional[Mapping[str, str]] = None,
                 time_budget_s: Optional[float] = None, started: Optional[float] = None, command: str = "",
                 continue_from: Optional[str] = None, **run_options) -> dict:
    """Run ``recipe``'s stages into ``out`` (``resume``: go on where ``recipe.json`` says it
    stopped). ``overrides`` / ``ppo_overrides`` (the command line's ``--set`` / ``--ppo-set``)
    apply to every stage, last; ``run_options``: further :class:`algos.run.RunSpec` fields
    (device, checkpoint_every, report_every, policy_out, ...). Returns the recipe state, whose
    ``complete`` says whether every stage ended; a time budget that runs out leaves it
    ``False``, with everything checkpointed for ``resume``. ``continue_from``: a policy folder
    this recipe wrote (a committed stage policy, say): a new run goes on from its stage
    (:func:`continuation`)."""
    import time

    from algos.policy_file import update_progress
    from algos.run import RunSpec, prepare_run, train_run

    started = time.perf_counter() if started is None else started
    check_recipe(recipe)
    state = load_state(out)
    if state and not resume:
        raise ValueError(f"--recipe: {out} already holds a run of recipe {state['recipe']!r}; "
                         "add --resume to go on, or pick another --out")
    if state and state["recipe"] != recipe.name:
        raise ValueError(f"--resume: {out} holds recipe {state['recipe']!r}, not {recipe.name!r}")
    start, done_in_start = 0, 0
    if continue_from is not None and not state:
        finished, start, done_in_start = continuation(recipe, continue_from)
        state = {"recipe": recipe.name, "stages": finished, "complete": False,
                 "continued_from": {"policy": continue_from, "stage_index": start, "samples": done_in_start}}
    state = state or {"recipe": recipe.name, "stages": [], "complete": False}
    if "continued_from" in state:  # also on --resume of such a run
        continue_from, start, done_in_start = (state["continued_from"][k] for k in ("policy", "stage_index", "samples"))
    cli_env, cli_ppo = dict(overrides or {}), dict(ppo_overrides or {})
    policy_dir = os.path.join(out, "policy")
    extra_outs = tuple(run_options.pop("policy_out", ()) or ())
    trained, set_ups = False, []
    for k, stage in enumerate(recipe.stages):
        if k < len(state["stages"]) and state["stages"][k]["ended_by"]:
            continue
        # a call always trains (as the runner runs at least one iteration); at a stage boundary a
        # budget with less left than this call's longest stage set-up (simulator build, kernel and
        # XLA compiles) stops instead of building a stage it could not train
        if trained and time_budget_s is not None:
            left = time_budget_s - (time.perf_counter() - started)
            if left < max(set_ups, default=0.0):
                if left > 0:
                    print(f"recipe {recipe.name}: {left:.0f} s of the time budget left, less than a stage's set-up "
                          f"here ({max(set_ups):.0f} s); stopping before stage {stage.name} (--resume goes on)",
                          flush=True)
                break
        folder = stage_dir(out, k, stage)
        previous = state["stages"][k - 1] if k else {}
        continuing = continue_from is not None and k == start
        first = k == 0 and not continuing
        spec = RunSpec(
            out=folder, envs=envs or recipe.envs, seed=seed, command=command, time_budget_s=time_budget_s,
            resume=os.path.exists(os.path.join(folder, "checkpoints")),
            robots=stage.robots or (recipe.robots if first else None),
            terrain=stage.terrain or (recipe.terrain if first else None),
            policy_arch=recipe.policy_arch if first else None,
            overrides={**(recipe.overrides if first else {}), **stage.overrides, **cli_env},
            ppo_overrides={**(recipe.ppo_overrides if first else {}), **stage.ppo_overrides, **cli_ppo},
            init_from=None if first else continue_from if continuing else os.path.join(previous["folder"], "policy"),
            policy_out=(policy_dir, *extra_outs), **run_options)
        stage_started, loop_before = time.perf_counter(), _loop_seconds(folder)
        run = prepare_run(spec)
        per_iteration = run.config.num_steps * run.config.num_envs
        carried = (done_in_start // per_iteration, done_in_start) if continuing else (0, 0)
        target = math.ceil(stage.samples / per_iteration) - carried[0]
        done = _iteration(folder) if spec.resume else 0
        columns = stage_columns(os.path.join(folder, "metrics.csv"), stage.stop) if stage.stop and spec.resume else (
            {m: [] for m in stage.stop.metrics()} if stage.stop else {})
        stop_when, fired = _stop_callback(stage.stop, columns, carried[0], per_iteration)
        recipe_info = {"recipe": {"name": recipe.name, "stage": stage.name, "stage_index": k,
                                  "stages": [s for s in state["stages"][:k]], "complete": False}}
        already = stage.stop is not None and stage.stop.met(columns, (carried[0] + done) * per_iteration)
        if done < target and not already:
            train_run(dataclasses.replace(run, spec=dataclasses.replace(spec, iterations=target - done)),
                      started=started, stop_when=stop_when, extra_progress=recipe_info)
            trained = True
        reached = _iteration(folder)
        ended_by = "stop" if (already or fired()) else "samples" if reached >= target else None
        record = _stage_record(k, stage, folder, previous, ended_by, carried)
        if trained:  # this call's seconds in the stage outside its iterations
            set_ups.append(time.perf_counter() - stage_started - (_loop_seconds(folder) - loop_before))
        state["stages"] = state["stages"][:k] + [record]
        save_state(out, state)
        if ended_by is None:
            break
    state["complete"] = len(state["stages"]) == len(recipe.stages) and all(s["ended_by"] for s in state["stages"])
    save_state(out, state)
    if state["stages"]:
        last = state["stages"][-1]
        info = {"name": recipe.name, "stage": last["name"], "stage_index": last["index"],
                "stages": state["stages"], "complete": state["complete"]}
        for directory in (policy_dir, *extra_outs):
            update_progress(directory, recipe=info)
    return state


def continuation(recipe: Recipe, policy_dir: str) -> tuple[list[dict], int, int]:
    """Where a run of ``recipe`` goes on from ``policy_dir``, a policy it wrote: (the records of
    the stages that policy finished, marked ``from_policy``; the index of the stage to run next;
    the samples that stage already had). A policy cut mid-stage continues that stage for the
    samples it lacks; its stop condition starts a fresh window."""
    path = os.path.join(policy_dir, "policy.json")
    if not os.path.exists(path):
        raise ValueError(f"--init-from {policy_dir}: no policy.json there")
    with open(path) as f:
        progress = json.load(f).get("progress", {})
    info = progress.get("recipe")
    if not info or info.get("name") != recipe.name:
        named = f"recipe {info['name']!r}" if info else "no recipe"
        raise ValueError(f"--init-from {policy_dir}: its policy.json names {named}, not {recipe.name!r}")
    def next_stage(finished: list[dict]) -> int:
        if len(finished) >= len(recipe.stages):
            raise ValueError(f"--init-from {policy_dir}: every stage of recipe {recipe.name!r} is done there")
        return len(finished)

    finished = [dict(r, from_policy=True) for r in info["stages"] if r.get("ended_by")]
    start = next_stage(finished)
    mid_stage = info.get("stage_index") == start and not info.get("complete")
    samples = int(progress.get("samples", 0)) if mid_stage else 0
    if samples >= recipe.stages[start].samples:  # cut after its last iteration, before it was marked
        finished.append({"index": start, "name": recipe.stages[start].name, "folder": policy_dir,
                         "iterations": int(progress.get("iteration", 0)), "samples": samples,
                         "ended_by": "samples", "from_policy": True})
        return finished, next_stage(finished), 0
    return finished, start, samples


def _loop_seconds(folder: str) -> float:
    """The seconds of training iterations a stage's run has had over all its calls."""
    from algos.run import PROGRESS_FILE, calls_loop_seconds

    path = os.path.join(folder, PROGRESS_FILE)
    if not os.path.exists(path):
        return 0.0
    with open(path) as f:
        return calls_loop_seconds(json.load(f))


def _iteration(folder: str) -> int:
    from algos.run import PROGRESS_FILE

    path = os.path.join(folder, PROGRESS_FILE)
    if not os.path.exists(path):
        return 0
    with open(path) as f:
        return int(json.load(f)["iteration"])
