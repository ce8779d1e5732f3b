"""Is the terrain collider sound? The same team under random actions (an untrained policy's
std of 0.5) on the ground plane and on a heightfield whose tiles are flat (``rough`` at level
0: every sample at height 0), so that both surfaces are the same plane and any difference is
the collider's; then on the top level's rough cells (U[-0.1, 0.1] m) and stairs (7 cm), off
the flat spawn pad.

    python -m eval.diagnose.terrain_contacts --robots 2 --worlds 16 --steps 100 --json PATH

Reported per surface:
- terminations per 1000 world-steps, by cause (the environment's terms). On the spawn pad
  through the environment (``TeamCarryEnv``); off the pad through the simulator with the
  environment's termination functions (``measured_by``), since the environment spawns on pads;
- the share of active terrain contacts whose normal is more than 25 deg from vertical, by
  robot geom type, and the deepest of them: on a flat surface every normal is vertical.

Colliders: on the plane MuJoCo Warp's analytic plane colliders; on the heightfield either MuJoCo
Warp's (``mujoco``: GJK/EPA against the triangular prisms of the heightfield cells,
``collision_convex.ccd_hfield_kernel``) or ``newtoncarry.sim.terrain_collider`` (``cells``). MuJoCo C,
stepping the same team on the same heightfield, is the reference. See ``docs/terrain-contacts.md``.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

GEOM_TYPES = {2: "sphere", 3: "capsule", 5: "cylinder", 6: "box"}
VERTICAL_COS = float(np.cos(np.radians(25.0)))


SURFACES = {
    # label: (terrain, collider, spawn); spawn "pad": level 0 of the first column (flat),
    # "top": the top level of the first column, off its flat spawn pad
    "plane": ("flat", "mujoco", "pad"),
    "flat_heightfield": ("rough", "mujoco", "pad"),
    "flat_heightfield_cells": ("rough", "cells", "pad"),
    "rough_top_mujoco": ("rough", "mujoco", "top"),
    "rough_top_cells": ("rough", "cells", "top"),
    "stairs_top_cells": ("stairs", "cells", "top"),
}
OFF_PAD = 3.6
"""Spawn offset from the tile centre along x [m]: the 4.4 m pad ends at 2.2 m and an N = 2
team reaches about 1.2 m from its centre, so it stands on the tile's cells."""


def collider_overrides(collider: str) -> dict:
    return {"model.sim.contacts.terrain_collider": collider}


def terminations(robots: int, terrain: str, worlds: int, steps: int, action_std: float, seed: int,
                 collider: str = "mujoco") -> dict:
    """Terminations per 1000 world-steps under N(0, action_std) actions, by cause."""
    import jax
    import jax.numpy as jnp

    from newtoncarry.env import TeamCarryEnv
    from newtoncarry.mdp.metrics import TERMINATION
    from newtoncarry.scenario import scenario

    env = TeamCarryEnv(scenario(robots=robots, terrain=terrain, envs=worlds, device="cpu",
                                overrides={"curriculum.initial_max_level": "0", **collider_overrides(collider)}))
    state, _ = env.reset(jax.random.PRNGKey(seed))
    step = jax.jit(env.step)
    key = jax.random.PRNGKey(seed + 1)
    counts: dict[str, int] = {}
    for _ in range(steps):
        key, k = jax.random.split(key)
        state, _, _, _, _, info = step(state, action_std * jax.random.normal(k, (worlds, env.action_dim)))
        for name, value in info.items():
            if name.startswith(TERMINATION) and getattr(value, "ndim", 0) == 1:
                counts[name[len(TERMINATION):]] = counts.get(name[len(TERMINATION):], 0) + int(jnp.sum(value))
    return {name: round(1000.0 * n / (worlds * steps), 2) for name, n in sorted(counts.items())}


def random_target_team(robots: int, terrain: str, worlds: int, action_std: float, seed: int,
                       collider: str = "mujoco", spawn_at: str = "pad"):
    """A team on the level-0 tile of the first terrain column (``spawn_at="pad"``) or off the
    pad of its top level (``"top"``, at the highest cell under the team, so it drops onto the
    cells), and a function that draws joint targets as an untrained policy would (default pose
    + action scale x N(0, std)): ``(cfg, sim, spawn, draw_targets)``."""
    from newtoncarry.joints import NUM_JOINTS, NUM_LEG_JOINTS
    from newtoncarry.sim.simulator import TeamSim
    from newtoncarry.scenario import scenario

    cfg = scenario(robots=robots, terrain=terrain, envs=worlds, device="cpu", overrides=collider_overrides(collider))
    sim = TeamSim(cfg.model, friction_floor=cfg.randomization.friction_range[0])
    grid = sim.terrain
    if spawn_at == "pad":
        x, y, z = *grid.tile_centers[0, 0], 0.0
    else:
        x, y = grid.tile_centers[-1, 0] + np.array([OFF_PAD, 0.0])
        around = np.mgrid[-1.5:1.5:61j, -1.5:1.5:61j].reshape(2, -1)
        z = float(grid.height_at(x + around[0], y + around[1]).max())
    spawn = np.tile([x, y, z, 0.0], (worlds, 1))
    scales = np.array([cfg.action_scale] * NUM_LEG_JOINTS + [cfg.arm_action_scale] * (NUM_JOINTS - NUM_LEG_JOINTS))
    rng = np.random.default_rng(seed)

    def draw_targets():
        noise = action_std * rng.normal(size=(worlds, robots, NUM_JOINTS))
        return np.tile(sim.default_q, (worlds, robots, 1)) + scales * noise

    return cfg, sim, spawn, draw_targets


def sim_terminations(robots: int, terrain: str, worlds: int, steps: int, action_std: float, seed: int,
                     collider: str, spawn_at: str) -> dict:
    """Terminations per 1000 world-steps by cause, stepping the simulator under random targets
    and judging each read-out with the environment's termination functions; ended worlds
    respawn. Also the contact-overflow steps (bits 2-5, not a termination)."""
    import jax.numpy as jnp

    from newtoncarry.mdp.terminations import TERMINATIONS, contact_capacity_overflow, guard_non_finite

    cfg, sim, spawn, draw_targets = random_target_team(robots, terrain, worlds, action_std, seed, collider, spawn_at)
    sim.reset_worlds(range(worlds), spawn=spawn)
    counts = dict.fromkeys(TERMINATIONS, 0)
    overflow_steps = 0
    for _ in range(steps):
        sim.set_inputs(targets=draw_targets())
        sim.step()
        # the read-out as the environment's step stage sees it (non-finite worlds zeroed)
        ro, finite = guard_non_finite({k: jnp.asarray(v) for k, v in sim.numpy_readout().items()})
        ended = np.zeros(worlds, dtype=bool)
        for name, term in TERMINATIONS.items():
            hit = np.asarray(term(ro, finite, cfg))
            counts[name] += int(hit.sum())
            ended |= hit
        overflow_steps += int(np.asarray(contact_capacity_overflow(ro)).sum())
        if ended.any():
            sim.reset_worlds(np.flatnonzero(ended), spawn=spawn)
    out = {name: round(1000.0 * n / (worlds * steps), 2) for name, n in sorted(counts.items())}
    out["contact_overflow"] = round(1000.0 * overflow_steps / (worlds * steps), 2)
    return out


def contact_normals(robots: int, terrain: str, worlds: int, steps: int, action_std: float, seed: int,
                    collider: str = "mujoco", spawn_at: str = "pad") -> dict:
    """Active terrain contacts of the last substep of each control step, by robot geom type:
    how many, the share with a normal off vertical, and the deepest of those [m]."""
    _, sim, spawn, draw_targets = random_target_team(robots, terrain, worlds, action_std, seed, collider, spawn_at)
    model, data = sim.solver.mj_model, sim.solver.mjw_data
    terrain_geoms = {i for i in range(model.ngeom) if model.geom_bodyid[i] == 0}
    sim.reset_worlds(range(worlds), spawn=spawn)
    rows = []  # (geom type, dist, |normal z|)
    for k in range(steps):
        sim.set_inputs(targets=draw_targets())
        sim.step()
        n = int(data.nacon.numpy()[0])
        geoms, dist, frame = data.contact.geom.numpy()[:n], data.contact.dist.numpy()[:n], data.contact.frame.numpy()[:n]
        for (g1, g2), d, f in zip(geoms, dist, frame):
            if d < 0.0 and (g1 in terrain_geoms) != (g2 in terrain_geoms):
                other = g2 if g1 in terrain_geoms else g1
                rows.append((int(model.geom_type[other]), float(d), abs(float(f[0][2]))))
        if k % 25 == 24:  # fallen teams would only add contacts of bodies lying inside the terrain
            sim.reset_worlds(range(worlds), spawn=spawn)
    out = {}
    table = np.array(rows) if rows else np.zeros((0, 3))
    for code, name in GEOM_TYPES.items():
        sel = table[table[:, 0] == code]
        if len(sel) == 0:
            continue
        tilted = sel[sel[:, 2] < VERTICAL_COS]
        out[name] = {"active_contacts": int(len(sel)), "tilted_share": round(len(tilted) / len(sel), 4),
                     "deepest_tilted_m": round(float(tilted[:, 1].min()), 4) if len(tilted) else None,
                     "deepest_m": round(float(sel[:, 1].min()), 4),
                     "depth_p99_m": round(float(np.percentile(sel[:, 1], 1)), 4)}
    return out


def standing_heights(robots: int, worlds: int, steps: int) -> dict:
    """A team standing under its default targets for ``steps`` control steps on the ground plane
    and on the flat heightfield with the cell collider (payload masses spread over 5-25 kg):
    base and payload heights on each, their largest difference [m], the feet's load, the OR of
    every world's overflow bits over the run, and the constraint rows used."""
    from newtoncarry.sim.simulator import TeamSim
    from newtoncarry.scenario import scenario

    masses = np.linspace(5.0, 25.0, worlds)
    out = {}
    for label, terrain, collider in (("plane", "flat", "mujoco"), ("flat_heightfield_cells", "rough", "cells")):
        cfg = scenario(robots=robots, terrain=terrain, envs=worlds, device="cpu", overrides=collider_overrides(collider))
        sim = TeamSim(cfg.model, friction_floor=cfg.randomization.friction_range[0])
        x, y = sim.terrain.tile_centers[0, 0]
        sim.reset_worlds(range(worlds), spawn=np.tile([x, y, 0.0, 0.0], (worlds, 1)), payload_mass=masses)
        overflow, nefc = 0, 0
        for _ in range(steps):
            sim.step()
            ro = sim.numpy_readout()
            overflow |= int(np.bitwise_or.reduce(ro["overflow"]))
            nefc = max(nefc, int(sim.solver.mjw_data.nefc.numpy().max()))
        out[label] = {"base_z_m": ro["base_pose"][..., 2].astype(float).round(4).tolist(),
                      "payload_z_m": ro["payload_pose"][:, 2].astype(float).round(4).tolist(),
                      "foot_force_n": ro["foot_force"].sum(axis=(1, 2)).astype(float).round(1).tolist(),
                      "hinge_error_max_m": round(float(ro["hinge_error"].max()), 4), "overflow_bits_or": overflow,
                      "nefc_max": nefc, "njmax": int(sim.solver.mjw_data.njmax)}
    a, b = out["plane"], out["flat_heightfield_cells"]
    out.update(robots=robots, worlds=worlds, steps=steps, payload_mass_kg=masses.round(2).tolist(),
               base_z_max_abs_diff_m=round(float(np.abs(np.subtract(a["base_z_m"], b["base_z_m"])).max()), 4),
               payload_z_max_abs_diff_m=round(float(np.abs(np.subtract(a["payload_z_m"], b["payload_z_m"])).max()), 4))
    return out


def mujoco_c_contacts(robots: int, terrain: str, episodes: int, steps: int, action_std: float, seed: int) -> dict:
    """The same team and random targets stepped by MuJoCo C (``SolverMuJoCo(use_mujoco_cpu=True)``,
    one world): active terrain contacts, the share with a normal off vertical, the deepest [m],
    and the episodes in which a body fell below 0.2 m under the surface."""
    import newton

    cfg, sim, spawn, draw_targets = random_target_team(robots, terrain, 1, action_std, seed)
    sc, mj, cc = cfg.model.sim, cfg.model.sim.mujoco, cfg.model.sim.contacts
    solver = newton.solvers.SolverMuJoCo(sim.model, use_mujoco_cpu=True, solver=mj.solver, integrator=mj.integrator,
                                         cone=mj.cone, iterations=mj.iterations, ls_iterations=mj.ls_iterations,
                                         impratio=mj.impratio, njmax=cc.njmax(robots), nconmax=cc.nconmax(robots))
    model, data = solver.mj_model, solver.mj_data
    dist, tilted, fell = [], 0, 0
    for _ in range(episodes):
        sim.reset_worlds([0], spawn=spawn)
        for _ in range(steps):
            sim.set_inputs(targets=draw_targets())
            sim.apply_inputs()
            for _ in range(sc.substeps):
                solver.step(sim.state_0, sim.state_1, sim.control, None, sc.dt)
                sim.state_0, sim.state_1 = sim.state_1, sim.state_0
                for c in data.contact[: data.ncon]:
                    if c.dist < 0.0 and (model.geom_bodyid[c.geom1] == 0) != (model.geom_bodyid[c.geom2] == 0):
                        dist.append(c.dist)
                        tilted += abs(c.frame[2]) < VERTICAL_COS
        fell += int(sim.state_0.body_q.numpy()[:, 2].min() < -0.2)
    return {"active_contacts": len(dist), "tilted_share": round(tilted / max(len(dist), 1), 4),
            "deepest_m": round(float(min(dist, default=0.0)), 4), "episodes": episodes, "episodes_fallen_through": fell}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", type=int, default=2)
    p.add_argument("--worlds", type=int, default=16)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--action-std", type=float, default=0.5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None)
    p.add_argument("--surfaces", nargs="+", choices=tuple(SURFACES), default=tuple(SURFACES))
    p.add_argument("--no-mujoco-c", action="store_true", help="skip the MuJoCo C reference")
    p.add_argument("--standing", action="store_true",
                   help="only the standing team on the plane against the flat heightfield with the cell collider")
    args = p.parse_args(argv)
    from eval.provenance import command_line, versions

    if args.standing:
        result = {"command": command_line("eval.diagnose.terrain_contacts", argv),
                  "versions": versions(), **standing_heights(args.robots, args.worlds, args.steps)}
        return _write(result, args.json)

    result = {"command": command_line("eval.diagnose.terrain_contacts", argv),
              "versions": versions(), "robots": args.robots, "worlds": args.worlds, "steps": args.steps,
              "action_std": args.action_std, "surfaces": {}}
    for label in args.surfaces:
        terrain, collider, spawn_at = SURFACES[label]
        run = (args.robots, terrain, args.worlds, args.steps, args.action_std, args.seed)
        if spawn_at == "pad":
            ended, measured_by = terminations(*run, collider=collider), "env"
        else:
            ended, measured_by = sim_terminations(*run, collider=collider, spawn_at=spawn_at), "sim, off the spawn pad"
        result["surfaces"][label] = {
            "terrain": terrain, "collider": collider, "spawn": spawn_at, "measured_by": measured_by,
            "terminations_per_1000_world_steps": ended,
            "terrain_contacts": contact_normals(*run, collider=collider, spawn_at=spawn_at),
        }
        print(label, json.dumps(result["surfaces"][label]), file=sys.stderr, flush=True)
    # MuJoCo C on the flat heightfield, the reference for MuJoCo Warp's collider (8 one-world episodes)
    if not args.no_mujoco_c:
        result["mujoco_c_flat_heightfield"] = mujoco_c_contacts(args.robots, "rough", 8, 50, args.action_std, args.seed)
    return _write(result, args.json)


def _write(result: dict, path: str | None) -> int:
    text = json.dumps(result, indent=2)
    print(text)
    if path:
        with open(path, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
