"""The evaluation suite: velocity tracking, disturbance rejection and a generalization grid.

    python -m eval.suite --policy policies/n2_flat --out docs/results/suite_n2 [--worlds W] [--seconds S]
        [--robots N] [--set PATH=VALUE ...] [--device cuda:0] [--quick] [--seed 0]
        [--experiments tracking disturbance generalization]

``--seconds`` is the tracking run's length (40 s in full); every experiment's times scale alike.

Writes ``tracking.json``, ``disturbance.json``, ``generalization.json`` (each with the
conditions' overrides as applied, times scaled under ``--quick``, and the first counted
world's time series at 10 Hz), ``summary.md``
and the grid's heat maps; ``python -m paper_figs.all --results OUT`` redraws the figures
from these files. The conditions are data in ``eval.conditions``; ``eval.trace`` has the
metrics. Every run drives the team with a fixed command from t = 0 (``eval.walking``'s
evaluation settings) and counts a world until its first episode ends.

- tracking (paper IV-A1): per command phase, xy velocity RMSE (and a motionless team's),
  settling time after the phase starts (median over the worlds whose xy error, as a 0.2 s
  running mean, comes to stay within 0.1 m/s for 1 s within their first episode, and their
  share; ``eval.trace.time_to_track``), RMS roll and pitch rates, maximum payload tilt,
  maximum hinge error.
- disturbance (IV-A2): one run per push; peak net arm force on the payload after the push
  (and its mean over the second before), recovery time (the same rule, from
  the push), survival, maximum hinge error and tilt.
- generalization: per cell, survival, xy RMSE, motionless xy RMSE, maximum hinge error and
  tilt, and the cost of transport: the joints' mechanical power (sum of |torque x velocity|)
  over (team weight x payload speed).
"""

from __future__ import annotations

import argparse
import os

import numpy as np

import eval.conditions as C
from eval.trace import (Trace, cost_of_transport, masked_max, rms, settle_summary, sim_failures, survival,
                        time_to_track, world_series)
from newtoncarry.logging import progress_bar

TIMED_OVERRIDES = ("randomization.push_time", "episode_length")
EXPERIMENTS = ("tracking", "disturbance", "generalization")


class Suite:
    """Runs conditions of one policy: ``run`` gives a rollout's :class:`eval.trace.Trace` arrays."""

    def __init__(self, policy, worlds: int, device, seed: int = 0, time_scale: float = 1.0, progress: bool = True,
                 robots=None, user_overrides=None):
        self.policy, self.worlds, self.device, self.seed = policy, worlds, device, seed
        self.time_scale, self.progress = time_scale, progress
        self.team = {} if robots is None else {"robots": robots}
        self.user_overrides = dict(user_overrides or {})  # --set, on top of every condition

    def overrides(self, condition_overrides: list[dict]) -> dict:
        """The condition's overrides on top of the evaluation settings, times scaled for ``--quick``."""
        from eval.walking import eval_overrides

        merged = C.merged(condition_overrides)
        for key in TIMED_OVERRIDES:
            if key in merged:
                merged[key] = f"{float(merged[key]) * self.time_scale:g}"
        if self.time_scale < 1.0:  # a shortened run walks less far: the default tile does, and builds faster
            merged.pop(C.TILE_SIZE, None)
        return eval_overrides(merged | self.user_overrides)

    def run(self, name: str, condition_overrides: list[dict], seconds: float, command, then=None, then_at=None):
        from eval.walking import schedule
        from eval.rollout import policy_env, rollout

        env = policy_env(self.policy, self.worlds, self.device, self.overrides(condition_overrides), **self.team)
        steps = int(round(seconds * self.time_scale / env.dt))
        at = (then_at or 0.0) * self.time_scale
        trace = Trace(env)
        bar = progress_bar(total=steps, desc=name, unit="step", enabled=self.progress, leave=False)

        def on_step(t, info, terminated, truncated):
            trace(t, info, terminated, truncated)
            bar.update(1)

        rollout(self.policy, env, steps, schedule(command, then, at, env.dt), self.seed, on_step)
        bar.close()
        return env, trace.arrays()


def tracking(suite: Suite, spec: dict = C.TRACKING) -> dict:
    env, a = suite.run(spec["name"], spec["overrides"], spec["seconds"], spec["command"], spec["then"],
                       spec["then_at"])
    T, switch = a["live"].shape[0], int(round(spec["then_at"] * suite.time_scale / env.dt))
    phases = []
    for command, start, stop in ((spec["command"], 0, switch), (spec["then"], switch, T)):
        live = a["live"][start:stop]
        settle = time_to_track(a["xy_err"], start, stop, env.dt, a["live"])
        phases.append({
            "command": list(command), "start_s": start * env.dt, "end_s": stop * env.dt,
            "xy_vel_rmse": rms(a["xy_err"][start:stop], live),
            "xy_vel_rmse_motionless": rms(np.linalg.norm(a["command"][start:stop, :, :2], axis=-1), live),
            "settling_time_s": settle_summary(settle, a["counted"]),
            "wx_rms": rms(a["payload_ang_vel"][start:stop, :, 0], live),
            "wy_rms": rms(a["payload_ang_vel"][start:stop, :, 1], live),
            "max_tilt_deg": masked_max(a["tilt_deg"][start:stop], live),
            "max_hinge_error_m": masked_max(a["hinge_error_m"][start:stop], live),
        })
    return {"condition": spec, "applied_overrides": suite.overrides(spec["overrides"]),
            "counted_worlds": int(a["counted"].sum()), "survival": survival(a), "sim_failures": sim_failures(a),
            "phases": phases, "series": world_series(a, env.dt)}


def disturbance(suite: Suite, pushes: list[dict] = C.DISTURBANCES, spec: dict = C.DISTURBANCE_RUN) -> dict:
    runs = []
    for push in pushes:
        env, a = suite.run(push["name"], [*spec["overrides"], push["overrides"]], spec["seconds"], spec["command"])
        T, at = a["live"].shape[0], env.push_step
        live, before = a["live"][at:], a["live"][max(at - int(round(1.0 / env.dt)), 0):at]
        force = np.linalg.norm(a["payload_force"], axis=-1)
        recovery = time_to_track(a["xy_err"], at, T, env.dt, a["live"])
        runs.append({
            "name": push["name"], "push_velocity_mps": list(push["push_velocity"]), "push_at_s": at * env.dt,
            "counted_worlds": int(a["counted"].sum()),
            "peak_force_N": masked_max(force[at:], live),
            "force_before_push_N": float(np.sum(force[:at][-before.shape[0]:] * before) / max(before.sum(), 1)),
            "recovery_time_s": settle_summary(recovery, a["counted"]),
            "survival": survival(a), "sim_failures": sim_failures(a),
            "max_hinge_error_m": masked_max(a["hinge_error_m"], a["live"]),
            "max_tilt_deg": masked_max(a["tilt_deg"], a["live"]),
            "series": world_series(a, env.dt)})
    return {"condition": spec, "applied_overrides": suite.overrides(spec["overrides"]), "runs": runs}


def cell_result(suite: Suite, cell: dict, spec: dict = C.GRID_RUN) -> dict:
    """One grid cell's run (``cell``: ``eval.conditions.grid_cells``'s form) and its metrics."""
    env, a = suite.run(cell["label"], cell["overrides"], spec["seconds"], spec["command"])
    live = a["live"]
    return {**cell, "applied_overrides": suite.overrides(cell["overrides"]),
            "counted_worlds": int(a["counted"].sum()), "survival": survival(a), "sim_failures": sim_failures(a),
            "xy_vel_rmse": rms(a["xy_err"], live),
            "xy_vel_rmse_motionless": rms(np.linalg.norm(a["command"][..., :2], axis=-1), live),
            "max_hinge_error_m": masked_max(a["hinge_error_m"], live),
            "max_tilt_deg": masked_max(a["tilt_deg"], live),
            "cost_of_transport": cost_of_transport(a)}


def generalization(suite: Suite, cells: list[dict], spec: dict = C.GRID_RUN) -> dict:
    return {"condition": spec, "factors": {k: list(v) for k, v in C.GRID_FACTORS.items()},
            "pairs": [list(p) for p in C.GRID_PAIRS], "nominal": C.NOMINAL_VALUES,
            "cells": [cell_result(suite, cell, spec) for cell in cells]}


def fmt(x, digits: int = 3) -> str:
    if isinstance(x, dict):  # a settle summary
        return "never" if x["median_s"] is None else f"{x['median_s']:.2f} s ({x['share']:.0%})"
    return "n/a" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{digits}g}"


def summary_markdown(results: dict) -> str:
    lines = []
    tr = results.get("tracking")
    if tr:
        lines += ["## Tracking (IV-A1)", "", f"survival {fmt(tr['survival'])}, {tr['counted_worlds']} worlds", "",
                  "| command | xy RMSE [m/s] | motionless [m/s] | settling (share) | wx RMS | wy RMS "
                  "| max tilt [deg] | max hinge [m] |", "|---|---|---|---|---|---|---|---|"]
        lines += [f"| {tuple(p['command'])} from {p['start_s']:.1f} s | {fmt(p['xy_vel_rmse'])} "
                  f"| {fmt(p['xy_vel_rmse_motionless'])} | {fmt(p['settling_time_s'])} | {fmt(p['wx_rms'])} "
                  f"| {fmt(p['wy_rms'])} | {fmt(p['max_tilt_deg'])} | {fmt(p['max_hinge_error_m'])} |"
                  for p in tr["phases"]]
    dist = results.get("disturbance")
    if dist:
        lines += ["", "## Disturbance rejection (IV-A2)", "",
                  "| push | peak force [N] | force before [N] | recovery (share) | survival | max hinge [m] |",
                  "|---|---|---|---|---|---|"]
        lines += [f"| {r['name']} | {fmt(r['peak_force_N'])} | {fmt(r['force_before_push_N'])} "
                  f"| {fmt(r['recovery_time_s'])} | {fmt(r['survival'])} | {fmt(r['max_hinge_error_m'])} |"
                  for r in dist["runs"]]
    grid = results.get("generalization")
    if grid:
        lines += ["", "## Generalization", "",
                  "| cell | survival | xy RMSE [m/s] | motionless [m/s] | max hinge [m] | max tilt [deg] "
                  "| cost of transport |", "|---|---|---|---|---|---|---|"]
        lines += [f"| {c['label']} | {fmt(c['survival'])} | {fmt(c['xy_vel_rmse'])} "
                  f"| {fmt(c['xy_vel_rmse_motionless'])} | {fmt(c['max_hinge_error_m'])} "
                  f"| {fmt(c['max_tilt_deg'])} | {fmt(c['cost_of_transport'])} |" for c in grid["cells"]]
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    from eval.cli import Defaults, add_policy_flags, open_policy, parse, wrote

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_policy_flags(p, Defaults(worlds=(64, 8), seconds=(C.TRACKING["seconds"], 4.0), out="suite",
                                 out_help="folder for the JSON files, summary.md and heat maps"), omit=("command",))
    p.add_argument("--quick", action="store_true", help="a smoke test: few worlds and seconds, a few cells")
    p.add_argument("--experiments", nargs="+", choices=EXPERIMENTS, default=list(EXPERIMENTS),
                   help="run only these; summary.md also reads the others' JSON files already in --out")
    args = parse(p, "eval.suite", argv)

    from algos.policy_file import PolicyFileError
    from eval.provenance import command_line, device_name, versions, write_json
    from eval.figures import plot_heatmaps
    from newtoncarry.overrides import parse_overrides

    policy = open_policy(args)
    quick = C.QUICK if args.quick else None
    worlds = min(args.worlds, quick["worlds"]) if quick else args.worlds
    # --seconds is the tracking run's length; every experiment's times shrink alike (--quick: QUICK["seconds"])
    time_scale = (quick["seconds"] if quick else args.seconds) / C.TRACKING["seconds"]
    suite = Suite(policy, worlds, args.device, args.seed, time_scale, robots=args.robots,
                  user_overrides=parse_overrides(args.overrides))
    cells = C.grid_cells()
    pushes = C.DISTURBANCES[:quick["disturbances"]] if quick else C.DISTURBANCES
    if quick:
        cells = [c for c in cells if c["label"] in quick["cells"]]
    meta = {"command": command_line("eval.suite", argv),
            "policy": args.policy, "worlds": worlds, "quick": bool(quick), "time_scale": suite.time_scale,
            "device": device_name(args.device), "versions": versions()}
    run = {"tracking": lambda: tracking(suite), "disturbance": lambda: disturbance(suite, pushes),
           "generalization": lambda: generalization(suite, cells)}
    try:
        results = {name: run[name]() for name in args.experiments}
    except (PolicyFileError, ValueError) as e:
        raise SystemExit(f"eval.suite: {e}") from None
    os.makedirs(args.out, exist_ok=True)
    for name, result in results.items():
        write_json(os.path.join(args.out, f"{name}.json"), meta | result)
    everything = {name: results[name] if name in results else read_json(os.path.join(args.out, f"{name}.json"))
                  for name in EXPERIMENTS}
    with open(os.path.join(args.out, "summary.md"), "w") as f:
        f.write(summary_markdown({k: v for k, v in everything.items() if v is not None}))
    if "generalization" in results:
        plot_heatmaps(results["generalization"], args.out)
    wrote(f"{args.out}/ ({', '.join(f'{n}.json' for n in results)}, summary.md)")
    return results


def read_json(path: str):
    """An earlier run's results file, or ``None``."""
    import json

    if not os.path.exists(path):
        return None
    with open(path) as f:
        return json.load(f)


if __name__ == "__main__":
    main()
