"""How hard the physics gets when a policy moves the team: solver iterations, step time and
hinge gap of a settled standing team against the same team under random joint targets
(default pose + 0.5 rad x N(0, 1), like an untrained policy), for several solver caps.

    python -m eval.solver_load --robots 4 --worlds 16 --device cpu --caps 20 10 6 4 --json PATH

It explains why ``eval.bench``'s (d)/(a) ratio compares different physics: (a) times a
standing team, while the environment section runs wherever the policy takes the teams,
and MuJoCo Warp's captured solver loop runs until the slowest world converges.
``solver_iterations`` are those of the last substep of each control step.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def measure(robots: int, worlds: int, device: str, iterations: int, ls_iterations: int, steps: int, seed: int) -> dict:
    import mujoco_warp as mjw

    from newtoncarry.config import ModelConfig, SimConfig, TeamConfig
    from newtoncarry.sim import TeamSim

    sim = TeamSim(ModelConfig(team=TeamConfig(num_robots=robots), num_worlds=worlds,
                              sim=SimConfig(device=device, iterations=iterations, ls_iterations=ls_iterations)))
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


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", type=int, default=4)
    p.add_argument("--worlds", type=int, default=16)
    p.add_argument("--device", default="cpu")
    p.add_argument("--caps", type=int, nargs="+", default=[20, 10, 6, 4], help="solver iteration caps")
    p.add_argument("--steps", type=int, default=40, help="control steps timed in each state")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    from eval.bench import device_name, versions, write_json

    out = {"command": "python -m eval.solver_load " + " ".join(sys.argv[1:] if argv is None else argv),
           "device": device_name(args.device), "versions": versions(), "robots": args.robots,
           "worlds": args.worlds, "results": []}
    for cap in args.caps:
        out["results"].append(measure(args.robots, args.worlds, args.device, cap, min(cap, 10), args.steps, args.seed))
        print(json.dumps(out["results"][-1]), flush=True)
        if args.json:
            write_json(args.json, out)
    return out


if __name__ == "__main__":
    main()
