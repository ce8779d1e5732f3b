"""One training run: its settings (:class:`RunSpec`), its folder and history, and :func:`train_run`,
which builds the environment and calls ``algos.runner.train``.

A run folder holds ``scenario.json`` (the environment's arguments), ``config.json`` (PPO),
``metrics.csv``, TensorBoard event files, ``checkpoints/`` (exact ``resume``) and ``policy/``, the
compact policy file (``algos.policy_file``) rewritten at every checkpoint. A run started from a
policy (``init_from``) takes that policy's team size, terrain and overrides unless the spec
changes them, and says which fields it changed. Over a chain of runs the policy folder keeps the
whole history: its ``policy.json`` lists every call (``progress.calls``) and its ``metrics.csv``
holds every run's rows, steps numbered on from the earlier policy's.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
import warnings
from typing import Callable, Mapping, Optional, Sequence

from algos.checkpoint import atomic_write
from newtoncarry.scenario import SCENARIO_FILE, load_scenario, save_scenario, scenario

PROGRESS_FILE = "progress.json"
"""The run folder's record of its training progress, so that ``resume`` adds to it."""

EARLIER_METRICS_FILE = "earlier_metrics.csv"
"""The ``init_from`` policy's ``metrics.csv``, kept in the run folder so that every export of the
run's policy (resumed calls included) writes the whole chain's metrics beside it."""

DEFAULT_SCENARIO = {"robots": (2,), "terrain": "flat", "terrain_levels": None}
"""A fresh run's team and terrain when neither the spec nor an ``init_from`` policy names them."""


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """What one training call runs. ``None`` for ``robots``, ``terrain``, ``terrain_levels`` and
    ``policy_arch`` means "the ``init_from`` policy's, else the default"."""

    out: str
    envs: int = 8
    iterations: int = 40
    robots: Optional[tuple[int, ...]] = None
    terrain: Optional[str] = None
    terrain_levels: Optional[int] = None
    policy_arch: Optional[str] = None
    encoder: str = "per_robot"
    overrides: Mapping[str, str] = dataclasses.field(default_factory=dict)
    """``EnvConfig`` changes (dotted paths), on top of the ``init_from`` policy's own."""
    ppo_overrides: Mapping[str, str] = dataclasses.field(default_factory=dict)
    seed: int = 0
    resume: bool = False
    init_from: Optional[str] = None
    init_actor_only: bool = False
    checkpoint_every: int = 20
    time_budget_s: Optional[float] = None
    """Seconds for this call from ``started`` (build and compile included)."""
    device: Optional[str] = None
    gpus: Optional[int] = None
    policy_out: tuple[str, ...] = ()
    """Folders that also get the compact policy at every checkpoint (``out/policy`` always does)."""
    report_every: Optional[int] = None
    progress_bar: bool = True
    command: str = ""
    """The command line recorded in ``policy.json``."""


def team_sizes(robots: Sequence[int], envs: int) -> dict[int, int]:
    """``{N: worlds}``: the worlds split evenly over the sizes (``ValueError`` when they do not
    split or a size repeats)."""
    sizes = sorted(set(robots))
    if len(sizes) != len(robots):
        raise ValueError(f"--robots lists a team size twice: {list(robots)}")
    if envs % len(sizes):
        raise ValueError(f"--envs {envs} does not split evenly over the {len(sizes)} team sizes {sizes}")
    return {n: envs // len(sizes) for n in sizes}


def policy_scenario_args(policy) -> dict:
    """The scenario a policy was trained on, as a run's arguments: its team sizes, terrain,
    terrain rows and overrides."""
    saved = policy.scenario
    return {"robots": tuple(policy.team_sizes), "terrain": saved.get("terrain", "flat"),
            "terrain_levels": saved.get("terrain_levels"), "overrides": dict(saved.get("overrides") or {})}


def resolve_scenario(spec: RunSpec, init_policy=None) -> tuple[dict, dict]:
    """``(arguments, changes)``: the run's team sizes, terrain, terrain rows and overrides (the
    ``init_from`` policy's, then the spec's), and ``{field: (policy's, run's)}`` for each field
    the spec changed from the policy's."""
    base = policy_scenario_args(init_policy) if init_policy is not None else dict(DEFAULT_SCENARIO, overrides={})
    args = dict(base)
    for name in ("robots", "terrain", "terrain_levels"):
        value = getattr(spec, name)
        if value is not None:
            args[name] = tuple(value) if name == "robots" else value
    args["overrides"] = {**base["overrides"], **dict(spec.overrides)}
    changes = {}
    if init_policy is not None:
        for name in ("robots", "terrain", "terrain_levels"):
            if args[name] != base[name]:
                changes[name] = (base[name], args[name])
        for path, value in args["overrides"].items():
            if base["overrides"].get(path) != value:
                changes[path] = (base["overrides"].get(path), value)
    return args, changes


def check_init_policy(policy, sizes) -> None:
    """``ValueError`` unless ``policy`` reads every team size of this run (any N for a set or
    decentralized policy, its own N for a per_robot one)."""
    import numpy as np

    from algos.policy_file import PolicyFileError
    from newtoncarry.mdp.observations import observation_shapes

    for n in sizes:
        try:
            policy.check_observations({k: np.zeros((1, *s)) for k, s in observation_shapes(n).items()})
        except PolicyFileError:
            raise ValueError(f"--init-from: {policy.directory} is a policy for N = {policy.num_robots} robots, "
                             f"this run has --robots {n} (leave --robots out to keep the policy's)") from None


def check_run_config(config, env_kwargs: dict, sizes: dict[int, int], num_devices: int) -> None:
    """``ValueError`` for a run that cannot train: a bad PPO config, a batch that does not split
    into minibatches, a policy arch for one N on several sizes, or a bad environment config of
    any team size."""
    from algos.ppo_config import check_team_sizes, validate_ppo_config
    from newtoncarry.config import validate_env_config

    try:
        check_team_sizes(config, sizes)
    except ValueError as e:
        raise ValueError(f"--robots: {e} (--policy-arch set)") from None
    # several devices split the worlds and the update gathers them back, so the global W counts
    validate_ppo_config(config, sizes, num_devices)
    for n, worlds in sizes.items():
        validate_env_config(scenario(**dict(env_kwargs, robots=n, envs=worlds)))


def earlier_progress(out: str, resume: bool, init_policy) -> dict:
    """What this call continues and does not count in its own iterations: on ``resume`` the run's
    earlier calls (and whatever they continued), else the ``init_from`` policy's whole chain.
    ``calls`` lists those calls, ``first_iteration`` is this call's first."""
    path = os.path.join(out, PROGRESS_FILE)
    if resume and os.path.exists(path):
        with open(path) as f:
            saved = json.load(f)
        return {"samples_total": saved["samples_total"] - saved["samples"], "wall_s_total": saved["wall_s_total"],
                "calls": list(saved.get("calls", [])), "first_iteration": int(saved.get("iteration", 0)) + 1,
                "resumed": True}
    before = init_policy.meta.get("progress", {}) if init_policy is not None else {}
    return {"samples_total": int(before.get("samples_total", 0)),
            "wall_s_total": float(before.get("wall_s_total", 0.0)),
            "calls": list(before.get("calls", [])), "first_iteration": 1, "resumed": False}


def training_progress(ts, config, started: float, before: dict, init_policy, command: str, device: str,
                      train_loop_s: float) -> dict:
    """What a policy file records of how it was trained: samples and wall seconds of this call
    and, with ``before`` (:func:`earlier_progress`), of the calls and runs it continues; ``calls``
    appends this call (``train_loop_s``: its iterations' rollout + update seconds) to theirs."""
    samples = int(ts.iteration) * config.num_steps * config.num_envs
    seconds = time.perf_counter() - started
    init_from = init_policy.directory if init_policy is not None else None
    first = int(before["first_iteration"])
    call = {"iterations": [first, int(ts.iteration)], "command": command, "device": device,
            "samples": (int(ts.iteration) - first + 1) * config.num_steps * config.num_envs,
            "wall_s": round(seconds, 1), "train_loop_s": round(train_loop_s, 1),
            **({"resumed": True} if before["resumed"] else {"init_from": init_from})}
    return {"iteration": int(ts.iteration), "samples": samples, "wall_s": round(seconds, 1),
            "samples_total": samples + int(before["samples_total"]),
            "wall_s_total": round(seconds + float(before["wall_s_total"]), 1),
            "init_from": init_from, "command": command, "device": device,
            "calls": before["calls"] + [call]}


def loop_seconds(metrics_csv: str, first_iteration: int) -> float:
    """Rollout + update seconds of the rows of ``metrics_csv`` from ``first_iteration`` on."""
    import numpy as np

    from newtoncarry.logging import read_columns

    if not os.path.exists(metrics_csv):
        return 0.0
    cols = {k: np.asarray(v) for k, v in read_columns(
        metrics_csv, ["step", "perf/rollout_time_s", "perf/update_time_s"]).items()}
    mine = cols["step"] >= first_iteration
    return float(np.nansum(cols["perf/rollout_time_s"][mine]) + np.nansum(cols["perf/update_time_s"][mine]))


def calls_loop_seconds(progress: dict) -> float:
    """The seconds of training iterations over every call a ``progress`` record lists."""
    return sum(c.get("train_loop_s") or 0.0 for c in progress.get("calls", []))


def warp_device_of(jax_device) -> str:
    """The Warp device that shares memory with a JAX device (same CUDA ordinal)."""
    return "cpu" if jax_device.platform == "cpu" else f"cuda:{jax_device.id}"


@dataclasses.dataclass(frozen=True)
class PreparedRun:
    """A run checked and resolved, nothing built yet: :func:`prepare_run`'s result."""

    spec: RunSpec
    config: object
    env_kwargs: dict
    sizes: dict
    init_policy: object
    changes: dict


def prepare_run(spec: RunSpec) -> PreparedRun:
    """Resolve and check a run before anything is built or compiled: every configuration mistake
    is one ``ValueError`` line here (``algos.policy_file.PolicyFileError`` for a bad policy)."""
    from algos import policy_file
    from algos.ppo_config import resolve_ppo_config

    if spec.init_actor_only and not spec.init_from:
        raise ValueError("--init-actor-only: needs --init-from (the policy whose actor to take)")
    init_policy = None
    if spec.init_from:
        try:
            init_policy = policy_file.load_policy(spec.init_from)
        except policy_file.PolicyFileError as e:
            raise ValueError(f"--init-from: {e}") from None
    args, changes = resolve_scenario(spec, init_policy)
    sizes = team_sizes(args["robots"], spec.envs)
    if init_policy is not None:
        check_init_policy(init_policy, sizes)
    ppo_overrides = dict(spec.ppo_overrides)
    if init_policy is not None and init_policy.learning_rate is not None:
        # Start at the rate its training ended with: at the configured 1e-3 a fresh Adam's first
        # steps moved a trained n4_rough policy by KL 13.6 (clip fraction 0.95) in one update.
        ppo_overrides = {"learning_rate": str(init_policy.learning_rate), **ppo_overrides}
    if spec.policy_arch is not None:
        ppo_overrides = {"network.policy_arch": spec.policy_arch, **ppo_overrides}
    robots = list(sizes) if len(sizes) > 1 else next(iter(sizes))
    env_kwargs = dict(robots=robots, terrain=args["terrain"], envs=spec.envs, device=spec.device,
                      terrain_levels=args["terrain_levels"], overrides=args["overrides"])
    config = resolve_ppo_config(spec.envs, spec.encoder, ppo_overrides,
                                base=None if init_policy is None else init_policy.config)
    num_devices = 1 if len(sizes) > 1 else len(run_devices(spec.gpus))
    check_layout(spec.envs, sizes, num_devices)
    check_run_config(config, env_kwargs, sizes, num_devices)
    return PreparedRun(spec, config, env_kwargs, sizes, init_policy, changes)


def run_devices(gpus: Optional[int]) -> list:
    """The devices of the run, over all its processes (``jax.distributed``): each process's
    first ``gpus`` (all by default), process by process."""
    import jax

    per_process = [[d for d in jax.devices() if d.process_index == p] for p in range(jax.process_count())]
    return [d for own in per_process for d in (own[:gpus] if gpus else own)]


def check_layout(envs: int, sizes: dict, num_devices: int) -> None:
    """``ValueError`` for worlds that do not split evenly over the run's devices and processes,
    or a mixed-size run over several processes."""
    import jax

    processes = jax.process_count()
    if len(sizes) > 1 and processes > 1:
        raise ValueError(f"--robots {' '.join(map(str, sizes))}: mixed-size training runs on one device, "
                         f"not over {processes} processes")
    if envs % num_devices:
        raise ValueError(f"--envs {envs}: the worlds do not split evenly over the run's {num_devices} devices "
                         f"({processes} process(es)); use a multiple of {num_devices}")


def train_run(run: PreparedRun, started: Optional[float] = None,
              stop_when: Optional[Callable[[dict], bool]] = None, extra_progress: Optional[dict] = None):
    """Build the run's environment and train it (``algos.runner.train``); the policy is exported
    at every checkpoint. ``started``: the command's start (``time.perf_counter``), from which the
    spec's time budget counts; ``stop_when(metrics) -> bool`` ends the run after an iteration
    (a recipe stage's condition); ``extra_progress`` joins ``policy.json``'s progress (the recipe
    and its stages). Returns ``(train_state, history)``; raises ``guards.TrainingDiverged`` and
    ``guards.OutOfDeviceMemory`` with one-line messages."""
    import jax

    from algos import policy_file, runner, sharding
    from newtoncarry.env import MixedTeamEnv, TeamCarryEnv, make_device_envs
    from newtoncarry.logging import chain_csv, policy_metrics

    started = time.perf_counter() if started is None else started
    spec, config, env_kwargs, sizes, init_policy = run.spec, run.config, run.env_kwargs, run.sizes, run.init_policy
    mixed = len(sizes) > 1
    devices = run_devices(spec.gpus)
    local = [d for d in devices if d.process_index == jax.process_index()]
    lead = jax.process_index() == 0
    collider = scenario(**dict(env_kwargs, robots=min(sizes))).model.sim.contacts.terrain_collider
    if env_kwargs["terrain"] != "flat" and collider == "mujoco":
        # MuJoCo Warp's heightfield collider throws teams through the terrain (docs/terrain-contacts.md)
        warnings.warn(f"--terrain {env_kwargs['terrain']} with MuJoCo Warp's heightfield collider: its contacts "
                      "are unsound in 3.17 (docs/terrain-contacts.md); the default cell collider is not")
    if spec.resume and os.path.exists(os.path.join(spec.out, SCENARIO_FILE)):
        saved, _ = load_scenario(spec.out)
        changed = runner.config_diff(saved, env_kwargs)
        if changed:
            warnings.warn(f"resuming with scenario arguments that differ from the run's: {changed}")
    if lead:
        save_scenario(spec.out, **env_kwargs)
    if mixed:
        if spec.gpus and spec.gpus > 1:
            raise ValueError(f"--gpus {spec.gpus}: mixed-size training runs on one device (one MixedTeamSim)")
        env, mesh = MixedTeamEnv({n: scenario(**dict(env_kwargs, robots=n, envs=w)) for n, w in sizes.items()}), None
    elif len(devices) > 1:
        # one simulator per device of this process (Warp's device of the same ordinal), policy replicated
        own = dict(env_kwargs, envs=spec.envs * len(local) // len(devices))
        env = make_device_envs(scenario(**own), [warp_device_of(d) for d in local])
        mesh = sharding.make_mesh(devices)
    else:
        env, mesh = TeamCarryEnv(scenario(**env_kwargs)), None
    first_env = env[0] if isinstance(env, list) else next(iter(env.envs.values())) if mixed else env
    # the run folder always holds its policy (evaluations read it there); policy_out adds a copy
    policy_outs = [os.path.join(spec.out, "policy"), *spec.policy_out]
    # the shapes of what the policy reads (the env gives more views than one arch reads)
    from algos.ppo_config import make_networks_from_config

    reads = make_networks_from_config(config, first_env.action_dim).obs_keys
    obs_shapes = {k: first_env.observation_shapes[k] for k in reads}
    # a mixed run's policy file plays its smallest size by default (policy.json lists them all)
    policy_scenario = {k: v for k, v in env_kwargs.items() if k not in ("envs", "device")}
    policy_scenario["robots"] = first_env.num_robots

    before = earlier_progress(spec.out, spec.resume, init_policy)
    device = devices[0].device_kind
    # the policy folder carries the metrics of its whole chain of runs, the init_from ones first
    earlier_metrics = os.path.join(spec.out, EARLIER_METRICS_FILE)
    if lead and not before["resumed"]:
        init_metrics = None if init_policy is None else policy_metrics(init_policy.directory)
        if init_metrics is not None:
            chain_csv(init_metrics, None, earlier_metrics)  # a plain copy of a kept policy's gzipped log
        elif os.path.exists(earlier_metrics):
            os.remove(earlier_metrics)
    run_metrics = os.path.join(spec.out, "metrics.csv")

    def export_policy(ts):
        progress = training_progress(ts, config, started, before, init_policy, spec.command, device,
                                     loop_seconds(run_metrics, before["first_iteration"]))
        progress.update(extra_progress or {})
        for policy_out in policy_outs:
            policy_file.save_policy(
                policy_out, ts, config, runner.env_info(env if mixed else first_env), obs_shapes,
                scenario=policy_scenario, progress=progress)
            chain_csv(earlier_metrics, run_metrics, os.path.join(policy_out, "metrics.csv"))
        atomic_write(os.path.join(spec.out, PROGRESS_FILE), json.dumps(progress, indent=1).encode())

    budget = None if spec.time_budget_s is None else spec.time_budget_s - (time.perf_counter() - started)
    try:
        return runner.train(env, config, spec.out, iterations=spec.iterations, seed=spec.seed, resume=spec.resume,
                            checkpoint_every=spec.checkpoint_every, mesh=mesh, time_budget_s=budget,
                            init_policy=init_policy, init_actor_only=spec.init_actor_only, on_save=export_policy,
                            report_every=spec.report_every, progress=spec.progress_bar, stop_when=stop_when)
    except policy_file.PolicyFileError as e:
        raise ValueError(f"--init-from: {e}") from None
