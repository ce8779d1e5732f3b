"""How a policy's teams fall: per world of one deterministic rollout, its first termination
(time, cause) and what led to it, to tell tripping on cell edges from a robot dragging its
team down.

    python -m eval.diagnose.falls --policy policies/n4_rough [--worlds W] [--seconds S]
        [--robots N] [--command VX VY WZ] [--device cpu] [--set PATH=VALUE ...] [--out PATH.json]

Reported (``eval.walking``'s settings and metrics, ``--set`` on top): counts and shares of
each termination, time to the first one, for base-contact ends the robot(s) whose base touched
and whether they had a hip/thigh/shank on the ground in the second before, how many bases were
down at the end step, the payload tilt at the end and over the second before, the base height
above the terrain over that second against the run's median, and each swing's largest foot
clearance above the terrain, for surviving and falling worlds. A world counts until its
episode first ends.
"""

from __future__ import annotations

import argparse

import numpy as np

from eval.diagnose.solver_load import percentiles
from newtoncarry.mdp.metrics import MIN_SWING_S

LOOKBACK_S = 1.0
"""The window before an end that the lead-up figures look at [s]."""


def distribution(values, scale: float = 1.0) -> dict:
    """``percentiles`` plus p10 and the count."""
    v = np.asarray(values, dtype=np.float64).ravel()
    return {"count": int(v.size), "p10": float(np.percentile(scale * v, 10)) if v.size else None,
            **percentiles(v, scale)}


class FallRecorder:
    """``on_step`` hook for ``eval.walking.evaluate`` that records every world's lead-up to its
    first episode end; :meth:`summary` turns it into the report."""

    def __init__(self, env):
        from newtoncarry.mdp.terminations import TERMINATIONS

        self.env, self.sim, self.dt = env, env.sim, env.dt
        self.causes = tuple(TERMINATIONS)
        self.threshold = env.cfg.contact_threshold
        W, N = env.num_envs, env.num_robots
        self.alive = np.ones(W, dtype=bool)
        self.end_step = np.full(W, -1)
        self.end_causes: list[list[str]] = [[] for _ in range(W)]
        self.down_at_end: list[np.ndarray] = [np.zeros(N, dtype=bool) for _ in range(W)]
        self.base_height, self.base_down, self.leg_down, self.tilt = [], [], [], []  # per step
        self.swings: list[np.ndarray] = []  # per step, [swings, 3]: world, step it ended, peak clearance

    def on_step(self, t, info, terminated, truncated) -> None:
        from newtoncarry.mdp.metrics import ROBOTS, SWING_LANDED, SWING_PEAK, TERMINATION

        # the step's own read-outs: env.sim already holds the done worlds' new episodes
        ro = {k: np.asarray(v) for k, v in info[ROBOTS].items()}
        ended = np.asarray(terminated) | np.asarray(truncated)
        base = ro["base_pose"]
        self.base_height.append(base[..., 2] - self.sim.terrain.height_at(base[..., 0], base[..., 1]))
        self.base_down.append(ro["base_contact"] > self.threshold)
        self.leg_down.append(ro["leg_contact"] > self.threshold)
        self.tilt.append(np.asarray(info["payload_tilt_rad"]))
        flags = {name: np.asarray(info[TERMINATION + name]) > 0 for name in self.causes}
        for w in np.flatnonzero(self.alive & ended):
            self.end_step[w] = t
            self.end_causes[w] = [name for name in self.causes if flags[name][w]]
            self.down_at_end[w] = self.base_down[-1][w]
        # the env's swings (as training logs them) in the steps eval.walking counts
        counted = self.alive & (np.asarray(info["sim_failure"]) == 0)
        landed = ro[SWING_LANDED] & counted[:, None, None]
        w = np.nonzero(landed)[0]
        self.swings.append(np.stack([w, np.full(w.size, t), ro[SWING_PEAK][landed]], axis=1))
        self.alive &= ~ended

    def summary(self) -> dict:
        W, dt = self.env.num_envs, self.dt
        lookback = max(int(round(LOOKBACK_S / dt)), 1)
        base_height, base_down, leg_down = np.array(self.base_height), np.array(self.base_down), np.array(self.leg_down)
        tilt = np.array(self.tilt)
        fell = np.array([bool(c) for c in self.end_causes])
        by_cause = {name: int(sum(name in c for c in self.end_causes)) for name in self.causes}
        end_s = (self.end_step[fell] + 1) * dt

        base_ends, led_by_leg, lead_s, first_down, robots_down, leg_share_before = [], [], [], [], [], []
        tilt_end, tilt_before, height_median, height_last_min = [], [], [], []
        for w in np.flatnonzero(fell):
            e = self.end_step[w]
            window = slice(max(e - lookback, 0), e)  # the second before the end step
            tilt_end.append(tilt[e, w])
            tilt_before.append(tilt[max(e - lookback, 0):e + 1, w].max())
            down = self.down_at_end[w]
            # the robot to follow: the one whose base touched, else the lowest base at the end
            robot = np.flatnonzero(down) if down.any() else [int(np.argmin(base_height[e, w]))]
            height_median.append(np.median(base_height[:e + 1, w][:, robot]))
            height_last_min.append(base_height[max(e - lookback, 0):e + 1, w][:, robot].min())
            if "base_contact" not in self.end_causes[w] or not down.any():
                continue
            base_ends.append(w)
            robots_down.append(int(down.sum()))
            first_down.extend(int(r) for r in robot)
            legs = leg_down[window, w][:, robot]  # [steps, robots down]
            led_by_leg.extend(legs.any(axis=0))
            leg_share_before.extend(legs.mean(axis=0))
            for j in range(legs.shape[1]):
                if legs[:, j].any():
                    lead_s.append((legs.shape[0] - np.argmax(legs[:, j])) * dt)  # first leg contact -> end
        survivors = ~fell
        counted = np.arange(len(self.tilt))[:, None] <= np.where(fell, self.end_step, len(self.tilt))[None, :]
        swings = np.concatenate(self.swings, dtype=np.float64) if self.swings else np.zeros((0, 3))
        swing_fell = fell[swings[:, 0].astype(int)]
        swing_before_end = swing_fell & (swings[:, 1] >= self.end_step[swings[:, 0].astype(int)] - lookback)
        deg = 180.0 / np.pi
        return {
            "ends": {
                "terminated_worlds": int(fell.sum()), "share_terminated": float(fell.mean()),
                "by_cause": {name: {"worlds": n, "share_of_worlds": n / W, "share_of_ends": n / max(int(fell.sum()), 1)}
                             for name, n in by_cause.items()},
                "note": "a world's first termination; several causes can end the same step",
            },
            "time_to_end_s": distribution(end_s),
            "base_contact_ends": {
                "worlds": len(base_ends),
                "robots_down_at_end_step": {str(n): robots_down.count(n) for n in sorted(set(robots_down))},
                "first_down_robot_counts": {str(r): first_down.count(r) for r in range(self.env.num_robots)},
                "share_first_down_with_leg_contact_before": float(np.mean(led_by_leg)) if led_by_leg else None,
                "leg_contact_lead_s": distribution(lead_s),
                # the baseline the lead-up is read against: how often a leg touches on a normal step
                "leg_contact_share_of_steps": {
                    "robot_down_last_second": float(np.mean(leg_share_before)) if leg_share_before else None,
                    "surviving_worlds": float(leg_down[:, survivors].mean()) if len(leg_down) and survivors.any()
                    else None,
                },
                "note": f"leg contact: a hip, thigh or shank of the robot whose base touched, on the ground in "
                        f"the {LOOKBACK_S:g} s before the end step; lead: its first such step to the end",
            },
            "payload_tilt_deg": {
                "at_end": distribution(tilt_end, deg), "max_last_second": distribution(tilt_before, deg),
                "surviving_worlds_max": distribution(tilt.max(axis=0)[survivors] if len(tilt) else [], deg),
                "all_counted_steps": distribution(tilt[counted], deg) if len(tilt) else distribution([]),
            },
            "base_height_m": {
                "ending_worlds_run_median": distribution(height_median),
                "ending_worlds_last_second_min": distribution(height_last_min),
                "ending_worlds_drop": distribution(np.array(height_median) - np.array(height_last_min)),
                "surviving_worlds_median": distribution(
                    [np.median(base_height[:, w]) for w in np.flatnonzero(survivors)] if len(tilt) else []),
                "note": "base origin z minus the terrain height under it; ending worlds: the robot(s) whose "
                        "base touched (else the lowest base), median over its run against the minimum over "
                        f"the last {LOOKBACK_S:g} s",
            },
            "swing_clearance_m": {
                "surviving_worlds": distribution(swings[~swing_fell, 2]),
                "ending_worlds": distribution(swings[swing_fell, 2]),
                "ending_worlds_last_second": distribution(swings[swing_before_end, 2]),
                "note": f"per swing of at least {MIN_SWING_S:g} s ending in a touch-down (the env's, as "
                        "walk/swing_height_m counts them), its largest height of the foot sphere's lowest "
                        "point above the terrain under the foot centre",
            },
        }


def measure(policy, worlds: int, device, seconds: float, overrides: dict, seed: int = 0, command=None,
            robots=None) -> dict:
    """One rollout's falls (``command``: a fixed one, else sampled; ``robots``: another team size)."""
    from eval.walking import eval_overrides, evaluate, schedule
    from eval.rollout import policy_env

    env = policy_env(policy, worlds, device, eval_overrides(overrides), **({} if robots is None else {"robots": robots}))
    recorder = FallRecorder(env)
    walking = evaluate(policy, env, seconds, schedule(command, dt=env.dt), seed, progress=True,
                       on_step=recorder.on_step)  # minutes on a CPU
    return {"walking": walking, **recorder.summary()}


def main(argv=None) -> dict:
    from eval.cli import Defaults, add_policy_flags, open_policy, parse, wrote

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_policy_flags(p, Defaults(worlds=(16, 4), seconds=(30.0, 10.0), out=None, out_help="JSON file for the result"))
    args = parse(p, "eval.diagnose.falls", argv)

    from algos.policy_file import PolicyFileError
    from eval.provenance import command_line, device_name, versions, write_json
    from newtoncarry.overrides import parse_overrides

    if args.seconds <= 0:
        raise SystemExit(f"eval.diagnose.falls: --seconds must be positive, got {args.seconds}")
    overrides = parse_overrides(args.overrides)
    policy = open_policy(args)
    try:
        result = measure(policy, args.worlds, args.device, args.seconds, overrides, args.seed, args.command,
                         args.robots)
    except (PolicyFileError, ValueError) as e:
        raise SystemExit(f"eval.diagnose.falls: {e}") from None
    out = {"command": command_line("eval.diagnose.falls", argv),
           "device": device_name(args.device), "versions": versions(), "policy": args.policy,
           "worlds": args.worlds, "seconds": args.seconds, "overrides": overrides, **result}
    print(human_summary(out))
    if args.out:
        write_json(args.out, out)
        wrote(args.out)
    return out


def human_summary(out: dict) -> str:
    def fmt(d, key="p50", scale=1.0, unit=""):
        return "-" if d[key] is None else f"{scale * d[key]:.2f}{unit}"

    ends, base = out["ends"], out["base_contact_ends"]
    causes = ", ".join(f"{n} {c['worlds']}" for n, c in ends["by_cause"].items() if c["worlds"])
    t, tilt, h, c = out["time_to_end_s"], out["payload_tilt_deg"], out["base_height_m"], out["swing_clearance_m"]
    led = base["share_first_down_with_leg_contact_before"]
    return "\n".join([
        f"survival {out['walking']['survival']:.2f}; ended {ends['terminated_worlds']}/{out['worlds']} ({causes or 'none'})",
        f"time to end p10/p50/p90: {fmt(t, 'p10')}/{fmt(t)}/{fmt(t, 'p90')} s",
        f"base-contact ends {base['worlds']}: robots down at the end {base['robots_down_at_end_step']}, "
        f"leg contact in the second before: {'-' if led is None else f'{led:.2f}'}",
        f"payload tilt at end p50 {fmt(tilt['at_end'])} deg, max in the second before p50 {fmt(tilt['max_last_second'])} deg",
        f"base height: run median p50 {fmt(h['ending_worlds_run_median'])} m, last-second min p50 "
        f"{fmt(h['ending_worlds_last_second_min'])} m",
        f"swing clearance p10/p50/p90 [cm]: surviving {fmt(c['surviving_worlds'], 'p10', 100)}/"
        f"{fmt(c['surviving_worlds'], 'p50', 100)}/{fmt(c['surviving_worlds'], 'p90', 100)}, ending "
        f"{fmt(c['ending_worlds'], 'p10', 100)}/{fmt(c['ending_worlds'], 'p50', 100)}/{fmt(c['ending_worlds'], 'p90', 100)}",
    ])


if __name__ == "__main__":
    main()
