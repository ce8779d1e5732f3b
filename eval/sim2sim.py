"""Sim-to-sim: a policy's ONNX actor (onnxruntime, no JAX in the loop) drives plain MuJoCo.

    python -m eval.sim2sim --policy policies/n2_flat [--worlds 8] [--seconds 30]
        [--command VX VY WZ [--then-at S --then VX VY WZ]] [--set PATH=VALUE ...] [--seed 0]
        [--onnx F] [--out F.json] [--video out.mp4] [--viewer]

The team is the one ``SolverMuJoCo`` compiles (``newtoncarry.sim.export_mjcf``), on the
terrain of the policy's config (its cells as boxes within reach of the spawn tiles, or
``--terrain-geoms hfield``: one heightfield), in K = ``--worlds`` independent copies of
MuJoCo's C engine (``newtoncarry.sim.mujoco_cpu``). Everything else is the environment's: the
observations are ``newtoncarry.mdp.observations`` computed with numpy from ``MjData``; control
rate, PD targets (default pose + scale x clipped action), action scales, command sampling and
resampling, the push, spawn, friction and payload mass randomization follow the policy's stored
config with ``eval.walking``'s evaluation settings; the episode ends by ``mdp.terminations.TERMINATIONS``
(on the MuJoCo read-out) or the time limit. The metrics are ``eval.walking``'s
(``WalkingTally``), with the same JSON keys, plus ``onnx_max_abs_diff``: the largest difference
between the ONNX and the JAX actor on observations of this run (JAX runs after the loop).
Without ``--onnx`` the actor is exported first (``eval.export.onnx``; a set policy at the
team size of the config, ``--set model.team.num_robots=N``).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from eval.provenance import command_line, versions, write_json
from newtoncarry.logging import progress_bar

#: control steps between the observations kept for the ONNX-against-JAX check
CHECK_EVERY = 50


class Episodes:
    """What ``env.TeamCarryEnv`` samples and schedules for an episode, for K plain-MuJoCo worlds
    (numpy generator ``rng``; the same distributions, not the same draws)."""

    def __init__(self, cfg, team, rng: np.random.Generator):
        from newtoncarry.mdp.curricula import world_columns
        from newtoncarry.mdp.terminations import terrain_bounds
        from newtoncarry.joints import NUM_JOINTS, NUM_LEG_JOINTS

        self.cfg, self.team, self.rng, K = cfg, team, rng, team.num_worlds
        self.dt = team.control_dt
        self.max_steps = int(round(cfg.episode_length / self.dt))
        self.push_step = int(round(cfg.randomization.push_time / self.dt))
        self.resample_step = int(round(cfg.commands.resample_time / self.dt))
        self.action_scales = np.asarray([cfg.action_scale] * NUM_LEG_JOINTS
                                        + [cfg.arm_action_scale] * (NUM_JOINTS - NUM_LEG_JOINTS))
        grid = team.grid
        self.bounds = None if grid.is_flat else np.asarray(terrain_bounds(grid, cfg.terrain_edge_margin))
        if self.bounds is not None and team.region is not None:  # the exported part of the terrain
            inner = team.region + np.array([[1.0], [-1.0]]) * cfg.terrain_edge_margin
            self.bounds = np.stack([np.maximum(self.bounds[0], inner[0]), np.minimum(self.bounds[1], inner[1])])
        self.columns = world_columns(K, grid.tile_centers.shape[1], cfg.model.terrain.column_weights)

    def commands(self) -> np.ndarray:
        """``[K, 3]`` commands uniform over the top level's ranges (slow ones zeroed as the env does)."""
        c = self.cfg.commands
        level = c.initial_level if c.curriculum else c.num_levels - 1
        r = c.range_fraction(float(level)) * np.asarray(c.maxima)
        command = self.rng.uniform(-r, r, size=(self.team.num_worlds, 3))
        slow = np.linalg.norm(command[:, :2], axis=1) < c.min_lin_speed
        command[slow, :2] = 0.0
        return command.astype(np.float32)

    def pushes(self) -> np.ndarray:
        rc, K = self.cfg.randomization, self.team.num_worlds
        speed = self.rng.uniform(*rc.push_speed_range, size=K)
        if rc.push_direction == "sphere":
            d = self.rng.normal(size=(K, 3))
            d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-6)
        elif rc.push_direction == "fixed":
            d = np.broadcast_to(np.asarray(rc.push_vector) / np.linalg.norm(rc.push_vector), (K, 3))
        else:
            a = self.rng.uniform(-np.pi, np.pi, size=K)
            d = np.stack([np.cos(a), np.sin(a), np.zeros(K)], axis=1)
        return speed[:, None] * d

    def reset_all(self) -> None:
        """Every world at a fresh spawn on its tile, with sampled friction and payload mass."""
        rc, cc, grid = self.cfg.randomization, self.cfg.curriculum, self.team.grid
        top = min(cc.initial_max_level, grid.num_levels - 1)
        for w in range(self.team.num_worlds):
            level = self.rng.integers(min(cc.initial_min_level, top), top + 1)
            xy = grid.tile_centers[level, self.columns[w]] + self.rng.uniform(-rc.spawn_jitter, rc.spawn_jitter, 2)
            yaw = self.rng.uniform(-np.pi, np.pi) if rc.spawn_yaw else 0.0
            self.team.reset(w, [xy[0], xy[1], 0.0, yaw], self.rng.uniform(*rc.friction_range),
                            self.rng.uniform(*rc.payload_mass_range))


def run(policy, cfg, actor, seconds: float, worlds: int, command_at=None, seed: int = 0, progress: bool = False,
        on_step=None, team=None) -> dict:
    """The walking metrics of ``actor`` (``eval.export.onnx.OnnxActor``) driving ``worlds`` plain-MuJoCo
    copies of ``cfg``'s team for ``seconds``, and the kept observations (``"_checked_obs"``).
    ``on_step(t, team)`` sees every control step; ``team``: a ``MujocoTeam`` to reuse."""
    from eval.rollout import control_steps
    from eval.walking import WalkingTally
    from newtoncarry.mdp import observations
    from newtoncarry.sim.mujoco_cpu import MujocoTeam

    team = team if team is not None else MujocoTeam(cfg, worlds, reach=reach(cfg, seconds))
    K, N = team.num_worlds, team.num_robots
    ep = Episodes(cfg, team, np.random.default_rng(seed))
    ep.reset_all()
    steps, dt = control_steps(seconds, ep.dt), ep.dt
    tally = WalkingTally(K, dt)
    command = ep.commands()
    push = ep.pushes()
    actions = np.zeros((K, N, 16), np.float32)
    ro = team.readout()
    air, peak, last = np.zeros((K, N, 4), np.float32), np.zeros((K, N, 4), np.float32), np.zeros((K, N, 4), bool)
    alive = np.ones(K, bool)
    kept, worst_hinge = [], 0.0
    default_q = team.default_q.astype(np.float32)
    terms = step_terms(cfg, ep)
    bar = progress_bar(total=steps, desc="sim2sim", unit="step", enabled=progress, leave=False)
    started = time.perf_counter()
    for t in range(steps):
        fixed = command_at(t) if command_at is not None else None
        if fixed is not None:
            command = np.broadcast_to(np.asarray(fixed, np.float32), (K, 3)).copy()
        obs = observations.observe(observations.ObsInputs(ro, command, actions, default_q, team.anchors, cfg, np))
        if t % CHECK_EVERY == 0:
            kept.append(obs)
        actions = np.clip(actor(obs).reshape(K, N, 16), -cfg.clip_actions, cfg.clip_actions).astype(np.float32)
        targets = default_q + ep.action_scales * actions
        for w in np.flatnonzero(alive):
            team.step(w, targets[w], push[w] if t == ep.push_step else None)
        ro, terminated, truncated, air, peak, last, info = (
            _numpy(x) for x in terms(team.readout(), t, command, air, peak, last))
        tally.add(info, terminated, truncated)
        worst_hinge = max(worst_hinge, float(np.max(np.where(alive[:, None], ro["hinge_error"], 0.0))))
        alive &= ~(terminated | truncated)
        if t + 1 == ep.resample_step and command_at is None:
            command = ep.commands()
        if on_step is not None:
            on_step(t, team)
        bar.update(1)
        if not alive.any():
            break
    bar.close()
    result = tally.result(seconds, N) | {"max_hinge_error_m": worst_hinge,
                                         "wall_s": round(time.perf_counter() - started, 1)}
    result["_checked_obs"] = {k: np.concatenate([o[k] for o in kept]) for k in kept[0]}
    return result


def reach(cfg, seconds: float, commands=None) -> float:
    """[m] How far from its tile centre a team can get in ``seconds``: at the fastest of ``commands``
    (default the command ranges' corner), plus a team's span and the spawn jitter."""
    speeds = [np.hypot(*c[:2]) for c in commands] if commands else [np.hypot(*cfg.commands.maxima[:2])]
    return seconds * float(max(speeds)) + 3.0 + cfg.randomization.spawn_jitter


def step_terms(cfg, ep: Episodes):
    """The env's stages after the physics, jitted once, on a MuJoCo read-out: ``(ro, terminated,
    truncated, air_time, swing_peak, last_contact, info)`` with ``info`` as ``eval.walking``
    reads it (the non-finite guard, ``TERMINATIONS``, the time limit and the terrain's edge,
    feet air time and swing peaks)."""
    import jax
    import jax.numpy as jnp

    import newtoncarry.mdp.metrics as metrics
    import newtoncarry.mdp.terminations as env_terms
    from newtoncarry.frames import quat_rotate_inverse

    bounds = None if ep.bounds is None else jnp.asarray(ep.bounds)

    def terms(ro, t, command, air, peak, last):
        ro, finite = env_terms.guard_non_finite(ro)
        ended = {name: f(ro, finite, cfg) for name, f in env_terms.TERMINATIONS.items()}
        terminated = jnp.any(jnp.stack(list(ended.values())), axis=0)
        off_grid = env_terms.left_terrain(ro, bounds)
        truncated = ((t + 1 >= ep.max_steps) | off_grid) & ~terminated
        contact, first, air = metrics.feet_air_time(air, last, ro["foot_force"], cfg.contact_threshold, ep.dt)
        landed, landed_peak, peak = metrics.swing_peaks(peak, ro["foot_clearance"], first, air, contact | last)
        air = air * ~(contact | last)
        qp = ro["payload_pose"][:, 3:]
        info = {"command": command, "sim_failure": env_terms.sim_failure(ended).astype(jnp.float32),
                "payload_lin_vel": quat_rotate_inverse(qp, ro["payload_vel"][:, :3]),
                "payload_ang_vel": quat_rotate_inverse(qp, ro["payload_vel"][:, 3:]),
                metrics.LEFT_TERRAIN: (off_grid & ~terminated).astype(jnp.float32),
                metrics.SWINGS: jnp.sum(landed, axis=(1, 2)).astype(jnp.float32),
                metrics.SWING_PEAK_SUM: jnp.sum(landed_peak, axis=(1, 2))} | {
            metrics.TERMINATION + k: v.astype(jnp.float32) for k, v in ended.items()}
        return ro, terminated, truncated, air, peak, contact, info

    return jax.jit(terms)


def _numpy(tree):
    import jax

    return jax.tree.map(np.asarray, jax.device_get(tree))


def _renderer(team, path: str, fps: float = 25.0):
    """``on_step`` that renders world 0 to ``path`` (``eval.export.video``'s writer), and its closer."""
    import eval.export.video as video  # sets MUJOCO_GL before MuJoCo's renderer starts
    import mujoco

    width, height = 640, 480
    try:
        renderer = mujoco.Renderer(team.models[0], height, width)
    except Exception as e:  # the error's type depends on the backend
        raise ValueError(f"headless rendering with MUJOCO_GL={os.environ.get('MUJOCO_GL')} failed "
                                    f"({e}); install libegl1 libgl1-mesa-dri, or libosmesa6") from None
    writer = video.Mp4Writer(path, width, height, fps)
    camera = mujoco.MjvCamera()
    camera.distance, camera.azimuth, camera.elevation = 2.5 + 0.5 * team.num_robots, 135.0, -25.0
    stride = max(1, int(round(1.0 / (fps * team.control_dt))))

    def on_step(t, team):
        if t % stride == 0:
            camera.lookat[:] = team.datas[0].xpos[team.payload]
            renderer.update_scene(team.datas[0], camera)
            writer.send(renderer.render())

    return on_step, lambda: (writer.close(), renderer.close())


def _viewer(team):
    """``on_step`` that shows world 0 in MuJoCo's passive viewer, or None (one line) without a display."""
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        print("eval.sim2sim: --viewer needs a display (DISPLAY is not set); running without it")
        return None
    import mujoco.viewer

    handle = mujoco.viewer.launch_passive(team.models[0], team.datas[0])

    def on_step(t, team):
        handle.sync()
        time.sleep(max(0.0, team.control_dt - 0.001))

    return on_step


def actor_for(policy, num_robots: int, onnx_path: str | None, tmp: str):
    """``OnnxActor`` of ``onnx_path``, or of a fresh export of ``policy`` into ``tmp``."""
    import onnx

    from eval.export.onnx import OnnxActor, actor_model

    if onnx_path is None:
        onnx_path = os.path.join(tmp, "actor.onnx")
        arch = policy.config.network.policy_arch
        onnx.save(actor_model(policy, num_robots=num_robots if arch == "set" else None), onnx_path)
    return OnnxActor(onnx_path, policy, num_robots), onnx_path


def main(argv=None) -> dict:
    from eval.cli import Defaults, add_policy_flags, parse, team_change, wrote

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_policy_flags(p, Defaults(worlds=(8, 8), seconds=(30.0, 30.0), out=None, out_help="JSON file to write"))
    p.add_argument("--then", type=float, nargs=3, default=None, metavar=("VX", "VY", "WZ"))
    p.add_argument("--then-at", type=float, default=20.0, help="[s] when --then replaces --command")
    p.add_argument("--terrain-geoms", choices=("boxes", "hfield"), default="boxes",
                   help="terrain as the cells' boxes (the simulator's cells collider) or one heightfield")
    p.add_argument("--onnx", default=None, help="the policy's exported actor (default: export it now)")
    p.add_argument("--video", default=None, help="mp4 of world 0 (MuJoCo's renderer, headless)")
    p.add_argument("--viewer", action="store_true", help="MuJoCo's passive viewer on world 0 (needs a display)")
    args = parse(p, "eval.sim2sim", argv)  # MuJoCo runs on the CPU whatever --device says
    if args.then is not None and args.command is None:
        p.error("--then needs --command")
    if args.video:
        import eval.export.video  # noqa: F401  (picks MuJoCo's headless GL backend before MuJoCo loads)

    import mujoco

    from algos.policy_file import PolicyFileError, load_policy
    from eval.export.onnx import max_abs_diff
    from eval.rollout import policy_config
    from eval.walking import eval_overrides, schedule
    from newtoncarry.overrides import parse_overrides
    from newtoncarry.sim.mujoco_cpu import MujocoTeam

    hooks, closers = [], []
    try:
        policy = load_policy(args.policy)
        cfg = policy_config(policy, args.worlds, "cpu", eval_overrides(parse_overrides(args.overrides)),
                            **team_change(args))
        N = cfg.model.team.num_robots
        with tempfile.TemporaryDirectory() as tmp:
            actor, onnx_path = actor_for(policy, N, args.onnx, tmp)
            fixed = None if args.command is None else [args.command, args.then or args.command]
            team = MujocoTeam(cfg, args.worlds, args.terrain_geoms, reach(cfg, args.seconds, fixed))
            if args.video:
                hook, close = _renderer(team, args.video)
                hooks.append(hook)
                closers.append(close)
            if args.viewer and (hook := _viewer(team)) is not None:
                hooks.append(hook)
            command_at = schedule(args.command, args.then, args.then_at, team.control_dt)
            result = run(policy, cfg, actor, args.seconds, args.worlds, command_at, args.seed, progress=True,
                         on_step=(lambda t, tm: [h(t, tm) for h in hooks]) if hooks else None, team=team)
            checked = result.pop("_checked_obs")
            result["onnx_max_abs_diff"] = max_abs_diff(policy, actor, checked)
            result["onnx_checked_observations"] = int(len(checked["height_scan"]))
    except (PolicyFileError, ValueError) as e:
        raise SystemExit(f"eval.sim2sim: {e}") from None
    finally:
        for close in closers:
            close()
    out = {"command": command_line("eval.sim2sim", argv), "policy": args.policy, "simulator": "mujoco (C, CPU)",
           "onnx": args.onnx or "exported by this run", "progress": policy.meta.get("progress", {}), **result}
    from eval.walking import summary_line

    print(summary_line(out) + f"; ONNX against JAX: max |diff| {out['onnx_max_abs_diff']:.1e}")
    if args.out:
        write_json(args.out, out | {"device": "cpu", "versions": versions() | {"mujoco": mujoco.__version__}})
    written = [f for f in (args.out, args.video) if f]
    if written:
        wrote(*written)
    return out


if __name__ == "__main__":
    main()
