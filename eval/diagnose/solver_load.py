"""How hard the physics gets when a policy moves the team: solver iterations, step time and
hinge gap of a settled standing team against the same team under random joint targets
(default pose + 0.5 rad x N(0, 1), like an untrained policy), for several solver caps.

    python -m eval.diagnose.solver_load --robots 4 --worlds 16 --device cpu --caps 20 10 6 4 --json PATH

It explains why ``eval.perf.bench``'s (d)/(a) ratio compares different physics: (a) times a
standing team, while the environment section runs wherever the policy takes the teams,
and MuJoCo Warp's captured solver loop runs until the slowest world converges.
``solver_iterations`` are those of the last substep of each control step.

With ``--policy`` it measures the same on the states a trained policy visits (its own
environment, deterministic actions, ``eval.walking``'s settings and ``--set`` on top), one
rollout per solver setting, with that rollout's walking result, so that a lower cap's effect
on what the policy does shows next to its solver load:

    python -m eval.diagnose.solver_load --policy policies/n4_rough --worlds 16 --seconds 10
        --caps 20 10 6 4 [--ls-caps 10 4] [--command VX VY WZ] [--set PATH=VALUE ...] --json PATH
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def measure(robots: int, worlds: int, device: str, iterations: int, ls_iterations: int, steps: int, seed: int) -> dict:
    import mujoco_warp as mjw

    from newtoncarry.config import ModelConfig, MujocoConfig, SimConfig, TeamConfig
    from newtoncarry.sim.simulator import TeamSim

    sim = TeamSim(ModelConfig(team=TeamConfig(num_robots=robots), num_worlds=worlds,
                              sim=SimConfig(device=device, mujoco=MujocoConfig(iterations=iterations, ls_iterations=ls_iterations))))
    niter = sim.solver.mjw_data.solver_niter
    shape = (worlds, robots, 16)

    def run(targets_of_step):
        sim.step()  # compiles and captures outside the timing
        elapsed, iters, hinge, capped = 0.0, [], 0.0, 0
        for k in range(steps):
            sim.set_inputs(targets=targets_of_step(k))
            t0 = time.perf_counter()
            sim.step()
            elapsed += time.perf_counter() - t0
            r = sim.numpy_readout()
            iters.append(niter.numpy().copy())
            hinge = max(hinge, float(r["hinge_error"].max()))
            capped = max(capped, int(((r["overflow"] & int(mjw.OverflowType.ITERATIONS)) != 0).sum()))
        iters = np.array(iters)
        return {"ms_per_control_step": 1e3 * elapsed / steps, "solver_iterations_mean": float(iters.mean()),
                "solver_iterations_slowest_world_mean": float(iters.max(axis=1).mean()),
                "max_hinge_error_mm": 1e3 * hinge, "worlds_at_iteration_cap_max": capped}

    rng = np.random.default_rng(seed)
    standing = run(lambda k: np.broadcast_to(sim.default_q, shape))
    moving = run(lambda k: sim.default_q + 0.5 * rng.normal(size=shape))
    return {"iterations": iterations, "ls_iterations": ls_iterations, "standing": standing, "random_targets": moving}


def solver_settings(caps, ls_caps=None) -> list[tuple[int, int]]:
    """(iterations, line-search iterations) pairs: each cap with ``min(cap, 10)``, or with
    every one of ``ls_caps``; a cap below 1 is one ``SystemExit`` line."""
    if min(caps) < 1 or (ls_caps and min(ls_caps) < 1):
        raise SystemExit(f"eval.diagnose.solver_load: solver caps must be at least 1, got --caps {caps} --ls-caps {ls_caps}")
    return [(cap, ls) for cap in caps for ls in (ls_caps or [min(cap, 10)])]


def percentiles(values: np.ndarray, scale: float = 1.0) -> dict:
    """Mean, p50/p90/p99 and max of ``values`` x ``scale`` (None each where there are none)."""
    if values.size == 0:
        return {k: None for k in ("mean", "p50", "p90", "p99", "max")}
    v = scale * np.asarray(values, dtype=np.float64)
    return {"mean": float(v.mean()), **{f"p{q}": float(np.percentile(v, q)) for q in (50, 90, 99)},
            "max": float(v.max())}


def measure_policy(policy, worlds: int, device: str, iterations: int, ls_iterations: int, seconds: float,
                   overrides: dict, command_at=None, seed: int = 0) -> dict:
    """Solver load and walking result of one deterministic rollout of ``policy`` at the given
    solver caps. Counted: the (world, step)s of ``eval.walking.evaluate``, a world's steps until
    its episode first ends, without solver-failure steps (their read-out is no team state).
    At a cap: a substep of the control step stopped there unconverged (MuJoCo Warp's overflow
    bit), while ``solver_iterations`` are the last substep's."""
    import mujoco_warp as mjw

    from eval.walking import eval_overrides, evaluate
    from eval.rollout import policy_env

    caps = {"model.sim.mujoco.iterations": str(iterations), "model.sim.mujoco.ls_iterations": str(ls_iterations)}
    env = policy_env(policy, worlds, device, eval_overrides(overrides) | caps)
    sim = env.sim
    alive = np.ones(worlds, dtype=bool)
    iters, counted, at_cap, at_ls_cap, hinge, step_s = [], [], [], [], [], []
    last_return = [time.perf_counter()]

    def record(t, info, terminated, truncated):
        gap = np.asarray(info["hinge_error_m"])  # blocks until the step, physics included, has run
        step_s.append(time.perf_counter() - last_return[0])
        counted.append(alive & (np.asarray(info["sim_failure"]) == 0))
        iters.append(sim.solver.mjw_data.solver_niter.numpy().copy())  # .copy(): a view on the CPU
        overflow = sim.readout.overflow.numpy()  # bits of every substep of the control step
        at_cap.append((overflow & int(mjw.OverflowType.ITERATIONS)) != 0)
        at_ls_cap.append((overflow & int(mjw.OverflowType.LS_ITERATIONS)) != 0)
        hinge.append(gap)
        alive[:] = alive & ~(np.asarray(terminated) | np.asarray(truncated))
        last_return[0] = time.perf_counter()

    walking = evaluate(policy, env, seconds, command_at, seed, on_step=record)
    mask = np.array(counted)
    iters = np.array(iters)
    # the captured solver loop runs until the slowest world of the step converged
    slowest = [row[live].max() for row, live in zip(iters, mask) if live.any()]
    return {
        "iterations": iterations, "ls_iterations": ls_iterations,
        "counted_world_steps": int(mask.sum()),
        "solver_iterations": percentiles(iters[mask]),
        "solver_iterations_slowest_world_mean": float(np.mean(slowest)) if slowest else None,
        "share_at_iteration_cap": float(np.array(at_cap)[mask].mean()) if mask.any() else None,
        "share_at_ls_iteration_cap": float(np.array(at_ls_cap)[mask].mean()) if mask.any() else None,
        "hinge_error_mm": percentiles(np.array(hinge)[mask], scale=1e3),
        "ms_per_control_step": 1e3 * float(np.mean(step_s[1:] or step_s)),  # the first step compiles
        "walking": walking,
    }


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", default=None, help="a policy folder: measure on the states it visits")
    p.add_argument("--robots", type=int, default=None, help="random-target mode: team size (default 4)")
    p.add_argument("--worlds", type=int, default=16)
    p.add_argument("--device", default="cpu")
    p.add_argument("--caps", type=int, nargs="+", default=[20, 10, 6, 4], help="solver iteration caps")
    p.add_argument("--ls-caps", type=int, nargs="+", default=None,
                   help="line-search caps, each run with every cap (default: min(cap, 10))")
    p.add_argument("--steps", type=int, default=None,
                   help="random-target mode: control steps timed in each state (default 40)")
    p.add_argument("--seconds", type=float, default=10.0, help="--policy: rollout length [s]")
    p.add_argument("--command", type=float, nargs=3, default=None, metavar=("VX", "VY", "WZ"),
                   help="--policy: a fixed command (default: the env's, as eval.walking draws them)")
    p.add_argument("--set", action="append", default=[], metavar="PATH=VALUE", dest="overrides",
                   help="--policy: override any EnvConfig field")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    settings = solver_settings(args.caps, args.ls_caps)
    if args.policy is None and (args.overrides or args.command):
        raise SystemExit("eval.diagnose.solver_load: --set and --command need --policy")
    if args.policy is not None and (args.robots is not None or args.steps is not None):
        raise SystemExit("eval.diagnose.solver_load: --robots and --steps are for the random-target mode (no --policy)")
    if args.policy is None:
        robots, steps = args.robots or 4, args.steps or 40
        header = {"robots": robots, "worlds": args.worlds}

        def measure_setting(cap, ls):
            return measure(robots, args.worlds, args.device, cap, ls, steps, args.seed)
    else:
        measure_setting, header = policy_measurer(args)
    from eval.provenance import command_line, device_name, versions, write_json

    out = {"command": command_line("eval.diagnose.solver_load", argv),
           "device": device_name(args.device), "versions": versions(), **header, "results": []}
    for cap, ls in settings:
        out["results"].append(measure_setting(cap, ls))
        print(json.dumps(out["results"][-1]), flush=True)
        if args.json:
            write_json(args.json, out)
    return out


def policy_measurer(args):
    """``(cap, ls cap) -> measure_policy(...)`` for the CLI's arguments, and the JSON's header.
    A bad policy, ``--set`` or ``--seconds`` is one ``SystemExit`` line before any simulator is
    built (the first setting's ``policy_env`` applies the overrides before it builds one)."""
    from algos.policy_file import PolicyFileError, load_policy
    from eval.walking import schedule
    from newtoncarry.overrides import parse_overrides

    if args.seconds <= 0:
        raise SystemExit(f"eval.diagnose.solver_load: --seconds must be positive, got {args.seconds}")
    try:
        policy = load_policy(args.policy)
    except PolicyFileError as e:
        raise SystemExit(f"eval.diagnose.solver_load: {e}") from None
    overrides = parse_overrides(args.overrides)

    def run(cap, ls):
        try:
            return measure_policy(policy, args.worlds, args.device, cap, ls, args.seconds, overrides,
                                  schedule(args.command), args.seed)
        except (PolicyFileError, ValueError) as e:
            raise SystemExit(f"eval.diagnose.solver_load: {e}") from None

    header = {"policy": args.policy, "worlds": args.worlds, "seconds": args.seconds, "overrides": overrides,
              "ms_per_control_step_note": "wall time of the policy and environment step on this device; "
                                          "on the CPU it says nothing about GPU speed"}
    return run, header


if __name__ == "__main__":
    main()
