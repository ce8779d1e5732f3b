"""Train a team with PPO.

    python -m scenarios.train --robots N --terrain {flat,rough,stairs,mixed} --envs W \
        --iterations K --out DIR --seed S [--resume] [--encoder per_robot|shared] \
        [--policy-arch per_robot|set|decentralized] \
        [--set rewards.tracking_sigma=0.25 ...] [--time-budget SECONDS] [--gpus G] \
        [--init-from policies/NAME [--init-actor-only]] [--policy-out DIR] [--report-every K]

Mixed-size training: several sizes, ``--policy-arch set --robots 2 3 4 6 --envs 1024``, train one
set (or decentralized) policy on a ``MixedTeamEnv`` whose W worlds are split evenly over the
sizes (256 teams of each here), on one device; ``docs/design.md``, "Mixed-size training". A wider
payload mass range for such runs: ``--set randomization.payload_mass_range=5,45``.

With no flags it trains two robots on flat ground with 8 parallel teams on the CPU for a
few minutes: the README's main job. The run folder gets ``scenario.json`` (the
environment's arguments), ``config.json`` (PPO), ``metrics.csv`` and TensorBoard event
files, ``checkpoints/``, and ``policy/``, the compact policy file (``algos.policy_file``)
rewritten at every checkpoint; ``--resume`` continues the run exactly, ``--init-from`` starts a
new run from a policy folder (fresh optimizer and episodes, its PPO config unless overridden,
the learning rate its training ended with unless ``--ppo-set learning_rate`` says otherwise).
Over such a chain of runs and calls the policy folder keeps the whole history: its
``policy.json`` lists every call (``progress.calls``: iterations, samples, seconds, device,
command) and its ``metrics.csv`` holds every run's rows, steps numbered on from the
``--init-from`` policy's.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
import warnings

from newtoncarry.config import TERRAIN_CHOICES, apply_overrides, replace

from .teams import SCENARIO_FILE, load_scenario, parse_overrides, save_scenario, scenario


def parse_args(argv=None):
    p = argparse.ArgumentParser(description="Train a carrying team with PPO (Table IV).")
    p.add_argument("--robots", type=int, nargs="+", default=[2], metavar="N",
                   help="team size N (2..6); several sizes (--robots 2 3 4 6) train one set or decentralized "
                        "policy on all of them, --envs split evenly over the sizes")
    p.add_argument("--terrain", choices=TERRAIN_CHOICES, default="flat")
    p.add_argument("--envs", type=int, default=8, help="parallel teams W in all (paper: 2048)")
    p.add_argument("--iterations", type=int, default=40, help="PPO iterations to run in this call")
    p.add_argument("--out", default="runs/default", help="run folder")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in --out")
    p.add_argument("--encoder", choices=("per_robot", "shared"), default="per_robot")
    p.add_argument("--policy-arch", choices=("per_robot", "set", "decentralized"), default=None,
                   help="the networks (algos/set_networks.py); same as --ppo-set policy_arch=... "
                        "(default: per_robot, or the --init-from policy's)")
    p.add_argument("--checkpoint-every", type=int, default=20)
    p.add_argument("--device", default=None, help="Warp device for the simulation (cpu, cuda:0)")
    p.add_argument("--terrain-levels", type=int, default=None)
    p.add_argument("--set", action="append", default=[], metavar="PATH=VALUE", dest="overrides",
                   help="override any EnvConfig field, e.g. --set rewards.tracking_sigma=0.25 "
                        "--set model.sim.iterations=10 (repeatable; saved with the run)")
    p.add_argument("--ppo-set", action="append", default=[], metavar="PATH=VALUE", dest="ppo_overrides",
                   help="override any PPOConfig field, e.g. --ppo-set init_log_std=0 (std 1.0, rsl_rl's "
                        "start) --ppo-set learning_rate=3e-4 (repeatable; written to config.json)")
    p.add_argument("--time-budget", type=float, default=None,
                   help="stop cleanly (with a checkpoint) once this many seconds have passed since the "
                        "command started (build and compile included); --resume continues")
    p.add_argument("--init-from", default=None, metavar="POLICY_DIR",
                   help="start from a policy folder's parameters and normalizer (policies/<name>)")
    p.add_argument("--init-actor-only", action="store_true",
                   help="with --init-from: take its actor and normalizer only, the critic starts fresh "
                        "(the control of an A/B whose other arm's critic has to start fresh)")
    p.add_argument("--policy-out", default=None, metavar="DIR",
                   help="also write the compact policy here at every checkpoint (OUT/policy always "
                        "holds it)")
    p.add_argument("--report-every", type=int, default=None, metavar="K",
                   help="print a plain line of walking metrics every K iterations")
    p.add_argument("--gpus", type=int, default=None,
                   help="data-parallel training over this many devices, one simulator of W/G worlds "
                        "each (default: all visible)")
    args = p.parse_args(argv)
    for flag, value, least in (("--iterations", args.iterations, 0), ("--checkpoint-every", args.checkpoint_every, 1),
                               ("--report-every", args.report_every, 1), ("--gpus", args.gpus, 1)):
        if value is not None and value < least:
            p.error(f"{flag} must be >= {least}, got {value}")
    if args.time_budget is not None and args.time_budget <= 0:
        p.error(f"--time-budget must be > 0 s, got {args.time_budget}")
    return args


def team_sizes(robots: list[int], envs: int) -> dict[int, int]:
    """``{N: worlds}`` for ``--robots`` and ``--envs``: the worlds split evenly over the sizes
    (a ``SystemExit`` line when they do not split or a size repeats)."""
    sizes = sorted(set(robots))
    if len(sizes) != len(robots):
        raise SystemExit(f"--robots lists a team size twice: {robots}")
    if envs % len(sizes):
        raise SystemExit(f"--envs {envs} does not split evenly over the {len(sizes)} team sizes {sizes}")
    return {n: envs // len(sizes) for n in sizes}


def ppo_config(envs: int, encoder: str, overrides: dict[str, str], base=None):
    """The run's PPO config: ``base`` (a policy's, when continuing from one) or the defaults
    with this encoder, the env count of this run, then ``overrides``."""
    from algos.networks import NetworkConfig
    from algos.ppo import PPOConfig

    base = PPOConfig.from_flat(encoder_mode=encoder) if base is None else base
    # network settings may be named without their section: --ppo-set init_log_std=0
    net_names = {f.name for f in dataclasses.fields(NetworkConfig)}
    overrides = {("network." + k if k.partition(".")[0] in net_names else k): v for k, v in overrides.items()}
    return apply_overrides(replace(base, num_envs=envs), overrides)


PROGRESS_FILE = "progress.json"
"""The run folder's record of its training progress, so that ``--resume`` adds to it."""

EARLIER_METRICS_FILE = "earlier_metrics.csv"
"""The ``--init-from`` policy's ``metrics.csv``, kept in the run folder so that every export of
the run's policy (``--resume`` calls included) writes the whole chain's metrics beside it."""


def earlier_progress(out: str, resume: bool, init_policy) -> dict:
    """What this call continues and does not count in its own iterations: on ``--resume`` the
    run's earlier calls (and whatever they continued), else the ``--init-from`` policy's whole
    chain. ``calls`` lists those calls, ``first_iteration`` is this call's first."""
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


def training_progress(ts, config, started: float, before: dict, init_policy, argv, device: str,
                      train_loop_s: float) -> dict:
    """What a policy file records of how it was trained: samples and wall seconds of this call
    and, with ``before`` (:func:`earlier_progress`), of the calls and runs it continues; ``calls``
    appends this call (``train_loop_s``: its iterations' rollout + update seconds) to theirs."""
    samples = int(ts.iteration) * config.num_steps * config.num_envs
    seconds = time.perf_counter() - started
    command = "python -m scenarios.train " + " ".join(sys.argv[1:] if argv is None else argv)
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


def warp_device_of(jax_device) -> str:
    """The Warp device that shares memory with a JAX device (same CUDA ordinal)."""
    return "cpu" if jax_device.platform == "cpu" else f"cuda:{jax_device.id}"


def check_init_policy(policy, sizes) -> None:
    """``SystemExit`` unless ``policy`` reads every team size of this run (any N for a set
    or decentralized policy, its own N for a per_robot one)."""
    import numpy as np

    from algos.policy_file import PolicyFileError
    from newtoncarry.observations import observation_shapes

    for n in sizes:
        try:
            policy.check_observations({k: np.zeros((1, *s)) for k, s in observation_shapes(n).items()})
        except PolicyFileError:
            raise SystemExit(f"--init-from: {policy.directory} is a policy for N = {policy.num_robots} robots, "
                             f"this run has --robots {n}") from None


def check_run_config(config, env_kwargs: dict, sizes: dict[int, int], num_devices: int) -> None:
    """``ValueError`` for a run that cannot train: a bad PPO config, a batch that does not split
    into minibatches, a policy arch for one N on several sizes, or a bad environment config of
    any team size."""
    from algos import ppo
    from newtoncarry.config import validate_env_config

    try:
        ppo.check_team_sizes(config, sizes)
    except ValueError as e:
        raise ValueError(f"--robots: {e} (--policy-arch set)") from None
    # several devices split the worlds and the update gathers them back, so the global W counts
    ppo.validate_ppo_config(config, sizes, num_devices)
    for n, worlds in sizes.items():
        validate_env_config(scenario(**dict(env_kwargs, robots=n, envs=worlds)))


def one_line_warning(message, category, filename, lineno, line=None) -> str:
    """A warning as the CLI's user reads it: ``warning: <message>`` (no source path and line)."""
    return f"warning: {message}\n"


def main(argv=None):
    started = time.perf_counter()
    args = parse_args(argv)
    warnings.formatwarning = one_line_warning
    import jax

    from algos import policy_file, ppo, runner
    from newtoncarry.env import MixedTeamEnv, TeamCarryEnv, make_device_envs
    from newtoncarry.logging import chain_csv, policy_metrics

    sizes = team_sizes(args.robots, args.envs)
    mixed = len(sizes) > 1
    init_policy = None
    if args.init_actor_only and not args.init_from:
        raise SystemExit("--init-actor-only: needs --init-from (the policy whose actor to take)")
    if args.init_from:
        try:
            init_policy = policy_file.load_policy(args.init_from)
        except policy_file.PolicyFileError as e:
            raise SystemExit(f"--init-from: {e}") from None
        check_init_policy(init_policy, sizes)
    ppo_overrides = parse_overrides(args.ppo_overrides, "--ppo-set")
    if init_policy is not None and init_policy.learning_rate is not None:
        # Start at the rate its training ended with: at the configured 1e-3 a fresh Adam's first
        # steps moved a trained n4_rough policy by KL 13.6 (clip fraction 0.95) in one update.
        ppo_overrides = {"learning_rate": init_policy.learning_rate, **ppo_overrides}
    if args.policy_arch is not None:
        ppo_overrides = {"network.policy_arch": args.policy_arch, **ppo_overrides}
    devices = jax.devices()[: args.gpus] if args.gpus else jax.devices()
    robots = list(sizes) if mixed else args.robots[0]
    env_kwargs = dict(robots=robots, terrain=args.terrain, envs=args.envs, device=args.device,
                      terrain_levels=args.terrain_levels, overrides=parse_overrides(args.overrides))
    try:
        config = ppo_config(args.envs, args.encoder, ppo_overrides,
                            base=None if init_policy is None else init_policy.config)
        # every configuration mistake is one line here, before anything is built or compiled
        check_run_config(config, env_kwargs, sizes, 1 if mixed else len(devices))
    except ValueError as e:
        raise SystemExit(f"scenarios.train: {e}") from None
    if args.terrain != "flat" and env_kwargs["overrides"].get("model.sim.terrain_collider") == "mujoco":
        # MuJoCo Warp's heightfield collider throws teams through the terrain (docs/terrain-contacts.md)
        warnings.warn(f"--terrain {args.terrain} with MuJoCo Warp's heightfield collider: its contacts are unsound "
                      "in 3.17 (docs/terrain-contacts.md); the default cell collider is not")
    if args.resume and os.path.exists(os.path.join(args.out, SCENARIO_FILE)):
        saved, _ = load_scenario(args.out)
        changed = runner.config_diff(saved, env_kwargs)
        if changed:
            warnings.warn(f"resuming with scenario arguments that differ from the run's: {changed}")
    save_scenario(args.out, **env_kwargs)
    if mixed:
        if args.gpus and args.gpus > 1:
            raise SystemExit(f"--gpus {args.gpus}: mixed-size training runs on one device (one MixedTeamSim)")
        env, mesh = MixedTeamEnv({n: scenario(**dict(env_kwargs, robots=n, envs=w)) for n, w in sizes.items()}), None
    elif len(devices) > 1:
        # one simulator per device (Warp's device of the same ordinal), policy replicated
        env = make_device_envs(scenario(**env_kwargs), [warp_device_of(d) for d in devices])
        mesh = ppo.make_mesh(devices)
    else:
        env, mesh = TeamCarryEnv(scenario(**env_kwargs)), None
    first_env = env[0] if isinstance(env, list) else next(iter(env.envs.values())) if mixed else env
    # the run folder always holds its policy (evaluations read it there); --policy-out adds a copy
    policy_outs = [os.path.join(args.out, "policy")] + ([args.policy_out] if args.policy_out else [])
    # the shapes of what the policy reads (the env gives more views than one arch reads)
    reads = ppo.make_networks_from_config(config, first_env.action_dim).obs_keys
    obs_shapes = {k: first_env.observation_shapes[k] for k in reads}
    # a mixed run's policy file plays its smallest size by default (policy.json lists them all)
    policy_scenario = {k: v for k, v in env_kwargs.items() if k not in ("envs", "device")}
    policy_scenario["robots"] = first_env.num_robots

    before = earlier_progress(args.out, args.resume, init_policy)
    device = devices[0].device_kind
    # the policy folder carries the metrics of its whole chain of runs, the --init-from ones first
    earlier_metrics = os.path.join(args.out, EARLIER_METRICS_FILE)
    if not before["resumed"]:
        init_metrics = None if init_policy is None else policy_metrics(init_policy.directory)
        if init_metrics is not None:
            chain_csv(init_metrics, None, earlier_metrics)  # a plain copy of a kept policy's gzipped log
        elif os.path.exists(earlier_metrics):
            os.remove(earlier_metrics)
    run_metrics = os.path.join(args.out, "metrics.csv")

    def export_policy(ts):
        progress = training_progress(ts, config, started, before, init_policy, argv, device,
                                     loop_seconds(run_metrics, before["first_iteration"]))
        for policy_out in policy_outs:
            policy_file.save_policy(
                policy_out, ts, config, runner.env_info(env if mixed else first_env), obs_shapes,
                scenario=policy_scenario, progress=progress)
            chain_csv(earlier_metrics, run_metrics, os.path.join(policy_out, "metrics.csv"))
        with open(os.path.join(args.out, PROGRESS_FILE), "w") as f:
            json.dump(progress, f, indent=1)

    try:
        state, history = runner.train(env, config, args.out, iterations=args.iterations, seed=args.seed,
                                      resume=args.resume, checkpoint_every=args.checkpoint_every, mesh=mesh,
                                      time_budget_s=None if args.time_budget is None
                                      else args.time_budget - (time.perf_counter() - started),
                                      init_policy=init_policy, init_actor_only=args.init_actor_only,
                                      on_save=export_policy,
                                      report_every=args.report_every)
    except policy_file.PolicyFileError as e:
        raise SystemExit(f"--init-from: {e}") from None
    except (runner.TrainingDiverged, runner.OutOfDeviceMemory) as e:
        raise SystemExit(f"scenarios.train: {e}") from None
    last = history[-1] if history else {}
    print(f"done: {len(history)} iterations, mean tracking {last.get('tracking', float('nan')):.3f}, "
          f"samples/s {last.get('perf/samples_per_s', float('nan')):.0f}; run folder {args.out}")
    return state, history


if __name__ == "__main__":
    main()
