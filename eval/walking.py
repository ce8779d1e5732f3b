"""Does a policy walk? Payload velocity tracking in physical units, against a motionless team.

    python -m eval.walking --policy policies/n2_flat [--worlds W] [--seconds S] [--robots N]
        [--command VX VY WZ [--then-at S --then VX VY WZ]] [--set PATH=VALUE ...]
        [--device cuda:0] [--out F.json]

It prints one line (RMSEs, distance ratio, survival); ``--out`` writes the full result as JSON.

Every world starts an episode at t = 0 and runs the deterministic policy for ``--seconds``;
a world's steps count until its episode first ends (a termination, or the time limit).
Without ``--command`` the commands are drawn uniformly from the top level's ranges (no
zeroing of slow commands) and resampled at 20 s as in training. Reported, pooled over the
counted world-steps:

- ``xy_vel_rmse`` [m/s] and ``yaw_rate_rmse`` [rad/s] of the payload against the command,
  and the same for a motionless team (``*_motionless``: the RMS of the command itself);
- ``xy_vel_rmse_along`` and ``xy_vel_rmse_across`` [m/s]: ``xy_vel_rmse`` split along the
  commanded direction (too slow or too fast) and across it (drifting sideways); their squares
  add up to its square;
- ``distance_ratio``: distance covered along the commanded direction / commanded distance;
- ``survival``: share of worlds whose episode ended without a termination;
- ``sim_failures``: share of worlds ended by the solver failing (``terminations.SIM_FAILURES``; they
  count against survival, and their failed step is left out of the RMSEs);
- ``ended_by``: per termination (``terminations.TERMINATIONS``), the share of worlds it ended;
- ``left_terrain``: share of worlds truncated at the terrain's edge (not a failure);
- ``swing_height_m``: mean peak clearance of a foot's swing (of at least 0.1 s) above the
  terrain under it, its sphere's lowest point (null without a swing);
- ``by_command``: the same steps split by the commanded xy speed (``SPEED_EDGES``) and by its
  direction in the payload frame (forward, sideways or backward, 45 degrees either side of an
  axis): each class's share of the steps, its xy RMSE (and the part along the command), and its
  ``speed_ratio``, the payload's mean velocity along the command over the mean commanded speed,
  and its episode ends (``ends``, ``ends_per_min`` of the class's steps). It tells a team that is
  slow at every command from one that cannot go fast, or sideways, and where the teams fall.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from eval.provenance import command_line, device_name, versions, write_json
from newtoncarry.logging import progress_bar
from newtoncarry.mdp.metrics import LEFT_TERRAIN, SWING_PEAK_SUM, SWINGS, TERMINATION, WALK_SUMS

ENDED_BY = "ended_by/"
#: [m/s] edges of the commanded-speed classes of ``by_command`` (the top level reaches 1.12)
SPEED_EDGES = (0.25, 0.5, 0.75)
DIRECTIONS = ("forward", "sideways", "backward")


def command_classes(command):
    """One-hot ``[W, len(SPEED_EDGES) + 1]`` speed classes and ``[W, 3]`` direction classes
    (``DIRECTIONS``; all zero for a zero xy command) of the commands ``[W, 3]``."""
    import jax
    import jax.numpy as jnp

    cmd_xy = command[:, :2]
    speed = jnp.linalg.norm(cmd_xy, axis=1)
    by_speed = jax.nn.one_hot(jnp.searchsorted(jnp.asarray(SPEED_EDGES), speed, side="right"), len(SPEED_EDGES) + 1)
    forward, moving = jnp.abs(cmd_xy[:, 0]) >= jnp.abs(cmd_xy[:, 1]), speed > 0
    by_direction = jnp.stack([forward & (cmd_xy[:, 0] > 0), ~forward, forward & (cmd_xy[:, 0] < 0)], axis=1)
    by_direction = by_direction & moving[:, None]
    return by_speed, by_direction.astype(jnp.float32)


def evaluate(policy, env, seconds: float, command_at=None, seed: int = 0, progress: bool = False,
             on_step=None) -> dict:
    """The walking metrics of ``policy`` on ``env`` (see the module docstring). ``on_step``, if
    given, sees every step as ``eval.rollout.rollout``'s hook does, after the metrics'."""
    from eval.rollout import control_steps, rollout

    steps = control_steps(seconds, env.dt)
    if env.cfg.random_initial_time:
        raise ValueError("evaluate needs random_initial_time off, so that every episode starts at t = 0")
    tally = WalkingTally(env.num_envs, env.dt)
    bar = progress_bar(total=steps, desc="eval", unit="step", enabled=progress, leave=False)

    def count(t, info, terminated, truncated):
        tally.add(info, terminated, truncated)
        bar.update(1)
        if on_step is not None:
            on_step(t, info, terminated, truncated)

    started = time.perf_counter()
    rollout(policy, env, steps, command_at, seed, count)
    bar.close()
    return tally.result(seconds, env.num_robots) | {"wall_s": round(time.perf_counter() - started, 1)}


class WalkingTally:
    """The module docstring's sums over ``W`` worlds, fed one step at a time (``add``: the step's
    ``info`` as ``env.step`` returns it, its ``terminated`` and ``truncated``; a world counts until
    its episode first ends), and the metrics (``result``). ``evaluate`` feeds it the env's steps,
    ``eval.sim2sim`` those of plain MuJoCo, so both report the same keys computed the same way."""

    def __init__(self, num_worlds: int, dt: float):
        import jax
        import jax.numpy as jnp

        from newtoncarry.mdp.terminations import TERMINATIONS

        W = self.num_worlds = num_worlds
        self.dt = dt
        counters = ("steps", "xy_sq_err_along", "command_distance_m", "terminated", "sim_failures", "left_terrain",
                    SWINGS, SWING_PEAK_SUM, *(ENDED_BY + n for n in TERMINATIONS))
        self.sums = {k: jnp.zeros(W) for k in (*WALK_SUMS, *counters)} | {
            "by_speed": jnp.zeros((W, len(SPEED_EDGES) + 1, len(CLASS_SUMS))),
            "by_direction": jnp.zeros((W, len(DIRECTIONS), len(CLASS_SUMS)))}
        self.alive = jnp.ones(W, dtype=bool)
        self._accumulate = jax.jit(lambda sums, alive, info, terminated, truncated: _accumulate(
            sums, alive, info, terminated, truncated, dt))

    def add(self, info: dict, terminated, truncated) -> None:
        self.sums, self.alive = self._accumulate(self.sums, self.alive, info, terminated, truncated)

    def result(self, seconds: float, robots: int) -> dict:
        import jax

        from newtoncarry.mdp.terminations import TERMINATIONS

        dt = self.dt
        s = {k: np.asarray(v, dtype=np.float64) for k, v in jax.device_get(self.sums).items()}
        n = max(s["steps"].sum(), 1.0)
        distance = s["command_distance_m"].sum()
        return {
            "worlds": self.num_worlds, "seconds": seconds, "robots": robots,
            "xy_vel_rmse": float(np.sqrt(s["xy_sq_err"].sum() / n)),
            "xy_vel_rmse_motionless": float(np.sqrt(s["xy_sq_motionless"].sum() / n)),
            "xy_vel_rmse_along": float(np.sqrt(s["xy_sq_err_along"].sum() / n)),
            "xy_vel_rmse_across": float(np.sqrt(max(s["xy_sq_err"].sum() - s["xy_sq_err_along"].sum(), 0.0) / n)),
            "yaw_rate_rmse": float(np.sqrt(s["yaw_sq_err"].sum() / n)),
            "yaw_rate_rmse_motionless": float(np.sqrt(s["yaw_sq_motionless"].sum() / n)),
            "distance_ratio": float(s["progress_m"].sum() / distance) if distance > 0 else float("nan"),
            "travelled_along_command_m": float(s["progress_m"].mean()),
            "commanded_distance_m": float(s["command_distance_m"].mean()),
            "survival": float(1.0 - s["terminated"].mean()),
            "sim_failures": float(s["sim_failures"].mean()),
            # share of the worlds each termination ended (several can end the same step)
            "ended_by": {name: float(s[ENDED_BY + name].mean()) for name in TERMINATIONS},
            "left_terrain": float(s["left_terrain"].mean()),
            # mean peak clearance of the swings (at least metrics.MIN_SWING_S) of the episodes' steps
            "swing_height_m": float(s[SWING_PEAK_SUM].sum() / s[SWINGS].sum()) if s[SWINGS].sum() > 0 else None,
            "mean_episode_s": float(s["steps"].mean() * dt),
            "by_command": {
                "speed": [{"speed_m_s": [lo, hi], **class_metrics(c, n, dt)} for (lo, hi), c in
                          zip(zip((0.0, *SPEED_EDGES), (*SPEED_EDGES, None)), s["by_speed"].sum(axis=0))],
                "direction": [{"direction": d, **class_metrics(c, n, dt)} for d, c in
                              zip(DIRECTIONS, s["by_direction"].sum(axis=0))]},
        }


def _accumulate(sums, alive, info, terminated, truncated, dt: float):
    """``WalkingTally.add``'s jitted body: this step's increments of every sum, for the worlds still alive."""
    import jax.numpy as jnp

    from newtoncarry.mdp.metrics import along_command_sq_err, speed_and_along, walking_increments
    from newtoncarry.mdp.terminations import TERMINATIONS

    # the info's velocities and command are the step's, before any reset of the done worlds
    inc = walking_increments(info["command"], info["payload_lin_vel"], info["payload_ang_vel"], dt)
    live = alive.astype(jnp.float32)
    failed = alive & (info["sim_failure"] > 0)
    counted = live * (1.0 - failed)  # a diverged read-out is not a state of the team
    along_sq = along_command_sq_err(info["command"], info["payload_lin_vel"])
    speed, along = speed_and_along(info["command"], info["payload_lin_vel"])
    per_step = jnp.stack([jnp.ones_like(speed), inc["xy_sq_err"], along_sq, speed,
                          jnp.where(speed > 0, along, 0.0)], axis=1) * counted[:, None]
    ends = (terminated & alive).astype(jnp.float32)  # a sim failure's end counts too, as in survival
    per_step = jnp.concatenate([per_step, ends[:, None]], axis=1)  # [W, len(CLASS_SUMS)]
    by_class = {"by_" + name: sums["by_" + name] + jnp.einsum("wk,ws->wks", classes, per_step)
                for name, classes in zip(("speed", "direction"), command_classes(info["command"]))}
    sums = by_class | {k: sums[k] + inc[k] * counted for k in WALK_SUMS} | {
        "steps": sums["steps"] + counted,
        "xy_sq_err_along": sums["xy_sq_err_along"] + along_sq * counted,
        "command_distance_m": sums["command_distance_m"] + jnp.linalg.norm(info["command"][:, :2], axis=1)
        * dt * live,
        "terminated": sums["terminated"] + (terminated & alive).astype(jnp.float32),
        "sim_failures": sums["sim_failures"] + failed.astype(jnp.float32),
        "left_terrain": sums["left_terrain"] + live * info[LEFT_TERRAIN],
        SWINGS: sums[SWINGS] + counted * info[SWINGS],
        SWING_PEAK_SUM: sums[SWING_PEAK_SUM] + counted * info[SWING_PEAK_SUM]} | {
        ENDED_BY + name: sums[ENDED_BY + name] + (alive & (info[TERMINATION + name] > 0)).astype(jnp.float32)
        for name in TERMINATIONS}
    return sums, alive & ~(terminated | truncated)


#: the per-class sums of ``by_command``, in the order of ``evaluate``'s stack
CLASS_SUMS = ("steps", "xy_sq_err", "xy_sq_err_along", "speed", "along", "ends")


def class_metrics(sums, total_steps: float, dt: float) -> dict:
    """One command class's share of the counted steps, xy RMSE (and its part along the command),
    speed ratio, and its episode ends (terminations: falls, torn hinges, sim failures) with their
    rate per minute of the class's steps, from its ``CLASS_SUMS`` (None where it has no steps)."""
    c = dict(zip(CLASS_SUMS, (float(x) for x in sums)))
    if c["steps"] == 0:
        return {"share": 0.0, "xy_vel_rmse": None, "xy_vel_rmse_along": None, "speed_ratio": None,
                "ends": c["ends"], "ends_per_min": None}
    return {"share": c["steps"] / total_steps, "xy_vel_rmse": (c["xy_sq_err"] / c["steps"]) ** 0.5,
            "xy_vel_rmse_along": (c["xy_sq_err_along"] / c["steps"]) ** 0.5,
            "speed_ratio": c["along"] / c["speed"] if c["speed"] > 0 else None,
            "ends": c["ends"], "ends_per_min": c["ends"] / (c["steps"] * dt / 60.0)}


def walks(result: dict, min_distance_ratio: float = 0.7, max_rmse_share: float = 0.5) -> bool:
    """The shipped policies' bar for a fixed-command run: the payload covers at least
    ``min_distance_ratio`` of the commanded distance along the command, with an xy RMSE at most
    ``max_rmse_share`` of a motionless team's, and no episode terminates."""
    return (result["distance_ratio"] >= min_distance_ratio and result["survival"] == 1.0
            and result["xy_vel_rmse"] <= max_rmse_share * result["xy_vel_rmse_motionless"])


def schedule(first, then=None, then_at: float = 20.0, dt: float = 0.02):
    """``command_at(t)`` for a fixed command ``first``, changed to ``then`` at ``then_at`` s."""
    if first is None:
        return None
    switch = int(round(then_at / dt))
    return lambda t: list(then) if then is not None and t >= switch else list(first)


def eval_overrides(cfg_overrides: dict) -> dict:
    """Evaluation settings on top of the user's: episodes start together at t = 0, commands
    uniform over the top level's ranges (no curriculum, no zeroing of slow commands)."""
    return {"random_initial_time": "false", "commands.curriculum": "false",
            "commands.min_lin_speed": "0"} | dict(cfg_overrides)


def summary_line(r: dict) -> str:
    """``evaluate``'s result in one line of physical units."""
    return (f"{r['robots']} robots, {r['worlds']} worlds x {r['seconds']:g} s: xy velocity RMSE {r['xy_vel_rmse']:.3f} m/s "
            f"(motionless {r['xy_vel_rmse_motionless']:.3f}), yaw rate RMSE {r['yaw_rate_rmse']:.3f} rad/s, "
            f"distance ratio {r['distance_ratio']:.2f}, survival {r['survival']:.2f}, "
            f"mean episode {r['mean_episode_s']:.1f} s ({r['wall_s']:g} s wall)")


def main(argv=None) -> dict:
    from eval.cli import Defaults, add_policy_flags, open_policy_env, parse, wrote

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_policy_flags(p, Defaults(worlds=(256, 16), seconds=(30.0, 10.0), out=None,
                                 out_help="JSON file for the full result"))
    p.add_argument("--then", type=float, nargs=3, default=None, metavar=("VX", "VY", "WZ"),
                   help="the command after --then-at")
    p.add_argument("--then-at", type=float, default=20.0, help="[s] when --then replaces --command (default: 20)")
    args = parse(p, "eval.walking", argv)

    from algos.policy_file import PolicyFileError

    policy, env = open_policy_env(args, overrides=eval_overrides({}))
    try:
        result = evaluate(policy, env, args.seconds, schedule(args.command, args.then, args.then_at, env.dt),
                          args.seed, progress=True)
    except (PolicyFileError, ValueError) as e:
        raise SystemExit(f"eval.walking: {e}") from None
    out = {"command": command_line("eval.walking", argv),
           "policy": args.policy, "progress": policy.meta.get("progress", {}), **result}
    print(summary_line(result))
    if args.out:
        write_json(args.out, out | {"device": device_name(args.device), "versions": versions()})
        wrote(args.out)
    return out


if __name__ == "__main__":
    main()
