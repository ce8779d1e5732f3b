"""The scaling study: each policy over team sizes x payload masses (x terrains). Its command
line is ``scenarios.scaling``.

Every cell is one ``eval.suite`` grid cell (``cell_result``: the team walks at a fixed 0.5 m/s
forward for ``seconds`` from rest; survival, xy velocity RMSE and a motionless team's, hinge
error, tilt, cost of transport), with the team size as one more ``EnvConfig`` override
(``model.team.num_robots``). A policy built for one N (the paper's network) runs only at its
own N; the other cells say so. Sizes a policy did not train on are marked held out.

Per policy it also reports the samples its training took to reach the walking bar
(``samples_to_bar``, from the ``metrics.csv`` beside the policy, where there is one), and for
each decentralized policy the cost of decentralization: its xy RMSE and survival in every cell
against the best centralized policy's in the same cell (``decentralization_cost``).

:func:`write_results` writes ``scaling.json`` and ``summary.md``; the heat maps are drawn from
``scaling.json`` by ``paper_figs.scaling``.
"""

from __future__ import annotations

import itertools
import os

import numpy as np

import eval.conditions as C

BAR_WINDOW = 15
"""Training iterations whose median must clear the bar (one episode's blow-up spikes one)."""


def cells(robots: list[int], masses: list[float], terrain: str) -> list[dict]:
    """The N x mass cells on one terrain, in ``eval.conditions.grid_cells``'s form."""
    ground = {} if terrain == "flat" else C.GRID_FACTORS["terrain"][terrain]
    out = []
    for n, kg in itertools.product(robots, masses):
        out.append({"label": f"robots={n}, payload_mass_kg={kg:g}, terrain={terrain}",
                    "factors": {"robots": n, "payload_mass_kg": kg, "terrain": terrain},
                    "overrides": [C.NOMINAL, C.payload(kg), ground, {"model.team.num_robots": str(n)}]})
    return out


def samples_to_bar(metrics_csv: str | None, samples_per_iteration: int, samples_total=None,
                   min_distance_ratio: float = 0.7, max_rmse_share: float = 0.5):
    """Samples at the first training iteration whose last :data:`BAR_WINDOW` iterations clear
    ``eval.walking.walks``'s bar in median (distance ratio and xy RMSE against a motionless
    team's; survival is not in the training log). ``None`` if never or no log.

    Counted from the start of the policy's whole chain: the log's rows are its iterations, and
    ``samples_total`` (the policy file's) beyond them went to the policies it was initialised
    from. (The log's own ``perf/total_samples`` restarts with every ``--init-from`` run.)"""
    from newtoncarry.logging import read_columns
    from newtoncarry.mdp.metrics import DISTANCE_RATIO, XY_RMSE, XY_RMSE_MOTIONLESS
    from newtoncarry.logging import rolling_median

    if metrics_csv is None or not os.path.exists(metrics_csv):
        return None
    cols = read_columns(metrics_csv, [XY_RMSE, XY_RMSE_MOTIONLESS, DISTANCE_RATIO])
    ratio, rmse, still = (rolling_median(cols[k], BAR_WINDOW) for k in (DISTANCE_RATIO, XY_RMSE, XY_RMSE_MOTIONLESS))
    with np.errstate(invalid="ignore"):
        ok = np.flatnonzero((ratio >= min_distance_ratio) & (rmse <= max_rmse_share * still))
    ok = ok[ok >= BAR_WINDOW - 1]  # full windows only: a log's first iterations end few episodes
    if not ok.size:
        return None
    before = max((samples_total or 0) - len(ratio) * samples_per_iteration, 0)
    return float(before + (ok[0] + 1) * samples_per_iteration)


def study(policy_dirs: list[str], robots: list[int], masses: list[float], terrains: list[str], worlds: int,
          seconds: float, device=None, seed: int = 0, progress: bool = True) -> dict:
    from algos.policy_file import PolicyFileError, load_policy
    from eval.suite import Suite, cell_result
    from newtoncarry.logging import policy_metrics

    spec = C.GRID_RUN | {"seconds": seconds}
    out = []
    for directory in policy_dirs:
        policy = load_policy(directory)
        suite = Suite(policy, worlds, device, seed, progress=progress)
        sizes = sorted(policy.team_sizes)
        grids = {}
        for terrain in terrains:
            results = []
            for cell in cells(robots, masses, terrain):
                n = cell["factors"]["robots"]
                try:
                    result = cell_result(suite, cell, spec)
                except PolicyFileError as e:  # a one-N policy at another N
                    result = {**cell, "unsupported": str(e)}
                results.append(result | {"held_out": n not in sizes})
            grids[terrain] = {"factors": {"robots": robots, "payload_mass_kg": masses},
                              "pairs": [["robots", "payload_mass_kg"]],
                              "nominal": {"robots": sizes[0], "payload_mass_kg": masses[0]}, "cells": results}
        out.append({"policy": directory, "arch": policy.config.network.policy_arch, "trained_sizes": sizes,
                    "samples_to_bar": samples_to_bar(policy_metrics(directory),
                                                     policy.config.num_steps * policy.config.num_envs,
                                                     policy.meta.get("progress", {}).get("samples_total")),
                    "samples_trained": policy.meta.get("progress", {}).get("samples_total"), "grids": grids})
    result = {"condition": spec, "robots": robots, "masses": masses, "terrains": terrains, "worlds": worlds,
              "policies": out}
    return result | {"decentralization_cost": decentralization_cost(result)}


def decentralization_cost(result: dict) -> list[dict]:
    """Every cell a decentralized policy ran in, against the centralized policy with the lowest
    xy RMSE in that cell (same terrain, N and payload mass, same worlds and seed): positive
    ``xy_rmse_cost`` and negative ``survival_cost`` mean decentralization costs."""
    def measured(p):
        return {(t, c["factors"]["robots"], c["factors"]["payload_mass_kg"]): c
                for t, g in p["grids"].items() for c in g["cells"] if "unsupported" not in c}

    central = [(p["policy"], measured(p)) for p in result["policies"] if p["arch"] != "decentralized"]
    rows = []
    for p in (p for p in result["policies"] if p["arch"] == "decentralized"):
        for key, cell in measured(p).items():
            rivals = [(c[key]["xy_vel_rmse"], name, c[key]) for name, c in central if key in c]
            if not rivals:
                continue
            rmse, name, best = min(rivals, key=lambda r: r[0])
            rows.append({"policy": p["policy"], "against": name, "terrain": key[0], "robots": key[1],
                         "payload_mass_kg": key[2], "xy_vel_rmse": cell["xy_vel_rmse"], "against_xy_vel_rmse": rmse,
                         "xy_rmse_cost": cell["xy_vel_rmse"] - rmse, "survival": cell["survival"],
                         "against_survival": best["survival"], "survival_cost": cell["survival"] - best["survival"]})
    return rows


def summary_markdown(result: dict) -> str:
    from eval.suite import fmt

    lines = ["| policy | arch | trained N | samples to bar | samples trained |", "|---|---|---|---|---|"]
    lines += [f"| {p['policy']} | {p['arch']} | {p['trained_sizes']} | {fmt(p['samples_to_bar'])} "
              f"| {fmt(p['samples_trained'])} |" for p in result["policies"]]
    lines += ["", "| policy | terrain | N | payload [kg] | survival | xy RMSE [m/s] | motionless [m/s] "
              "| cost of transport |", "|---|---|---|---|---|---|---|---|"]
    for p in result["policies"]:
        for terrain, grid in p["grids"].items():
            for c in grid["cells"]:
                f = c["factors"]
                n = f"{f['robots']}{' (held out)' if c['held_out'] else ''}"
                if "unsupported" in c:
                    lines.append(f"| {p['policy']} | {terrain} | {n} | {f['payload_mass_kg']:g} | not for this N "
                                 "| | | |")
                    continue
                lines.append(f"| {p['policy']} | {terrain} | {n} | {f['payload_mass_kg']:g} | {fmt(c['survival'])} "
                             f"| {fmt(c['xy_vel_rmse'])} | {fmt(c['xy_vel_rmse_motionless'])} "
                             f"| {fmt(c['cost_of_transport'])} |")
    if result.get("decentralization_cost"):
        lines += ["", "Cost of decentralization: each decentralized policy against the best centralized one "
                  "in the same cell.", "", "| policy | against | terrain | N | payload [kg] | xy RMSE [m/s] "
                  "| against | difference | survival | against | difference |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        lines += [f"| {r['policy']} | {r['against']} | {r['terrain']} | {r['robots']} | {r['payload_mass_kg']:g} "
                  f"| {fmt(r['xy_vel_rmse'])} | {fmt(r['against_xy_vel_rmse'])} | {r['xy_rmse_cost']:+.3f} "
                  f"| {fmt(r['survival'])} | {fmt(r['against_survival'])} | {r['survival_cost']:+.2f} |"
                  for r in result["decentralization_cost"]]
    return "\n".join(lines) + "\n"


def write_results(result: dict, out_dir: str) -> None:
    """``scaling.json`` and ``summary.md`` of a study's result in ``out_dir``."""
    from eval.provenance import write_json

    os.makedirs(out_dir, exist_ok=True)
    write_json(os.path.join(out_dir, "scaling.json"), result)
    with open(os.path.join(out_dir, "summary.md"), "w") as f:
        f.write(summary_markdown(result))
