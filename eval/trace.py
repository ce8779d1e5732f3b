"""Per-step records of a rollout and the suite's metrics on them (``eval.suite``).

:class:`Trace` is an ``on_step`` for ``eval.rollout.rollout`` that keeps, on the host, what
the metrics need of every world: command, payload velocities (payload frame), net arm force
(world frame), worst hinge gap, payload tilt and the ends of episodes. A world counts from
t = 0 until its first episode ends (as in ``eval.walking``), and only if it started on the
terrain row ``curriculum.initial_max_level`` (``eval.conditions`` starts every world on that
row, the hardest).

The payload tilt and the team's mechanical power come from the step's info
(``payload_tilt_rad``, ``mechanical_power_w``).
"""

from __future__ import annotations

import numpy as np

from newtoncarry.sim.robot import ROBOT_MASS

GRAVITY_MPS2 = 9.81

TOLERANCE_MPS = 0.1
"""xy velocity error [m/s] that counts as tracking (settling and recovery times)."""
HOLD_S = 1.0
"""How long the smoothed error must stay within the tolerance [s]."""
SMOOTH_S = 0.2
"""Trailing window [s] of the error's running mean: a walking team's xy velocity oscillates by a
few cm/s with every step, so single steps leave the band while it tracks; a push's response
(tenths of a second at 1 m/s) is not averaged away."""
SERIES_HZ = 10.0
"""Rate of the world time series kept for the figures."""

class Trace:
    def __init__(self, env):
        self.dt = env.dt
        self.level = env.cfg.curriculum.initial_max_level
        robots = env.num_robots * ROBOT_MASS
        self.weight_n = (robots + float(np.mean(env.cfg.randomization.payload_mass_range))) * GRAVITY_MPS2
        self.steps = []

    def __call__(self, t, info, terminated, truncated):
        import jax

        keys = ["command", "payload_lin_vel", "payload_ang_vel", "payload_force", "hinge_error_m",
                "payload_tilt_rad", "mechanical_power_w", "curriculum/terrain_level", "sim_failure"]
        self.steps.append(jax.device_get({k: info[k] for k in keys} | {"terminated": terminated, "ended": terminated
                                                                         | truncated}))

    def arrays(self) -> dict:
        """``[T, W, ...]`` arrays, plus ``alive`` (each world's steps until its first episode
        ends), ``live`` (those measured: not a solver failure's read-out), ``counted`` ([W]:
        worlds on the measured terrain row) and ``tilt_deg``."""
        a = {k: np.stack([np.asarray(s[k]) for s in self.steps]) for k in self.steps[0]}
        ended_before = np.cumsum(a["ended"], axis=0) - a["ended"]  # the ending step itself still counts
        counted = a["curriculum/terrain_level"][0] == self.level
        if not counted.any():  # too few worlds to land one on the row: count them all rather than none
            counted = np.ones_like(counted)
        a["alive"] = (ended_before == 0) & counted[None]
        a["live"] = a["alive"] & (a["sim_failure"] == 0)
        a["counted"] = counted
        a["tilt_deg"] = np.degrees(a["payload_tilt_rad"])
        a["weight_n"] = self.weight_n
        a["xy_err"] = np.linalg.norm(a["command"][..., :2] - a["payload_lin_vel"][..., :2], axis=-1)
        return a


def cost_of_transport(a):
    """Mechanical power (sum of |joint torque x joint velocity|) / (team weight x payload speed),
    both averaged over the counted steps; ``None`` (JSON null) for a team that does not move."""
    live = a["live"]
    power = np.sum(a["mechanical_power_w"] * live) / max(live.sum(), 1)
    speed = np.sum(np.linalg.norm(a["payload_lin_vel"][..., :2], axis=-1) * live) / max(live.sum(), 1)
    return float(power / (a["weight_n"] * speed)) if speed > 1e-3 else None


def rms(x, mask):
    """The RMS over the masked entries; ``None`` (JSON null) where there is none (e.g. a
    command phase that starts after every counted world's episode ended)."""
    return float(np.sqrt(np.sum(np.square(x) * mask) / mask.sum())) if np.any(mask) else None


def masked_max(x, mask):
    """The maximum over the masked entries; ``None`` (JSON null) where there is none or it is NaN."""
    value = float(np.max(np.where(mask, x, -np.inf))) if mask.any() else float("nan")
    return value if np.isfinite(value) else None


def survival(a) -> float:
    """Share of the counted worlds whose first episode ended without a termination."""
    failed = np.any(a["terminated"] & a["alive"], axis=0)[a["counted"]]
    return float(1.0 - failed.mean())


def sim_failures(a) -> float:
    """Share of the counted worlds whose first episode the solver ended (``terminations.SIM_FAILURES``)."""
    return float(np.any((a["sim_failure"] > 0) & a["alive"], axis=0)[a["counted"]].mean())


def time_to_track(xy_err, start: int, stop: int, dt: float, live=None):
    """Seconds from step ``start`` until the xy error, averaged over the trailing
    :data:`SMOOTH_S`, first stays within :data:`TOLERANCE_MPS` for :data:`HOLD_S` before step
    ``stop`` (per world, ``None`` where it never does). Only ``live`` steps count as within
    (``Trace.arrays``): a world's next episode after it ended is not the team tracking."""
    hold, smooth = max(int(round(HOLD_S / dt)), 1), max(int(round(SMOOTH_S / dt)), 1)
    err = np.asarray(xy_err[start:stop], dtype=float)
    sums = np.cumsum(np.vstack([np.zeros((1, err.shape[1])), err]), axis=0)
    steps = np.arange(1, len(err) + 1)
    first = np.maximum(steps - smooth, 0)  # trailing windows, shorter at the start
    smoothed = (sums[steps] - sums[first]) / (steps - first)[:, None]
    within = smoothed <= TOLERANCE_MPS
    if live is not None:
        within &= live[start:stop].astype(bool)
    out = []
    for w in range(within.shape[1]):
        runs = np.convolve(within[:, w].astype(int), np.ones(hold, int), mode="valid")  # in-band steps per window
        begin = np.flatnonzero(runs == hold)
        out.append(float(begin[0] * dt) if begin.size else None)
    return out


def settle_summary(times: list, counted) -> dict:
    """Median time over the worlds that settle, and their share (JSON null where none do)."""
    done = [t for t, c in zip(times, counted) if c and t is not None]
    return {"median_s": float(np.median(done)) if done else None, "share": len(done) / max(int(np.sum(counted)), 1)}


def world_series(a, dt: float, hz: float = SERIES_HZ) -> dict:
    """The first counted world's record, downsampled to ``hz``, as lists (for the figures)."""
    w, every = int(np.flatnonzero(a["counted"])[0]), max(int(round(1.0 / (hz * dt))), 1)
    pick = slice(0, None, every)

    def col(x):
        return [round(float(v), 4) for v in x[pick, w]]

    v, om, f, c = a["payload_lin_vel"], a["payload_ang_vel"], a["payload_force"], a["command"]
    return {"world": w, "hz": 1.0 / (every * dt), "t_s": [round((i + 1) * dt, 3) for i in range(len(v))][pick],
            "cmd_vx": col(c[..., 0]), "cmd_vy": col(c[..., 1]), "cmd_wz": col(c[..., 2]),
            "vx": col(v[..., 0]), "vy": col(v[..., 1]), "vz": col(v[..., 2]),
            "wx": col(om[..., 0]), "wy": col(om[..., 1]), "wz": col(om[..., 2]),
            "force_x": col(f[..., 0]), "force_y": col(f[..., 1]), "force_z": col(f[..., 2]),
            "force_norm": col(np.linalg.norm(f, axis=-1)), "hinge_error_m": col(a["hinge_error_m"]),
            "tilt_deg": col(np.nan_to_num(a["tilt_deg"])), "live": [bool(x) for x in a["live"][pick, w]]}
