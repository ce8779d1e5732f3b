"""The evaluation suite's conditions (``python -m eval.suite``): every experiment is data here.

A condition is a list of dotted ``EnvConfig`` override dicts (merged left to right on top of
the policy's own environment) plus the run's command schedule. Adding a condition, a grid
value or a heat-map pair is one entry in :data:`TRACKING`, :data:`DISTURBANCES`,
:data:`GRID_FACTORS` or :data:`GRID_PAIRS`; no code changes.

Terrain difficulty is ``level / (num_levels - 1)``, so a single-row grid is flat. The terrain
conditions use two rows and start every world on row 1 (``curriculum.initial_min_level`` =
``initial_max_level`` = 1: exactly the configured heights); the suite counts the worlds that
start on row ``initial_max_level``, which is then all of them.
"""

from __future__ import annotations

import itertools
import math

#: The grid's centre: 15 kg (the training mean), friction 0.8 (the robot's nominal), flat
#: ground, no push. One 30 s episode at a fixed 0.5 m/s forward command.
NOMINAL = {
    "model.team.payload_mass": "15", "randomization.payload_mass_range": "15,15",
    "randomization.friction_range": "0.8,0.8", "model.terrain.kind": "flat", "model.terrain.num_levels": "1",
    # row 0 for every world, also for a policy whose own scenario starts its worlds higher
    "curriculum.initial_max_level": "0", "curriculum.initial_min_level": "0",
    "randomization.push_speed_range": "0,0", "randomization.push_time": "15",
    "randomization.push_direction": "horizontal", "episode_length": "30",
    "model.terrain.column_weights": "",  # a training mix of tile types does not fit one kind's columns
}


def payload(kg: float) -> dict:
    # the reset samples the mass from the range; the model's nominal mass is set to match
    return {"model.team.payload_mass": f"{kg:g}", "randomization.payload_mass_range": f"{kg:g},{kg:g}"}


def friction(mu: float) -> dict:
    return {"randomization.friction_range": f"{mu:g},{mu:g}"}


#: [m] Tile edge of the experiments' terrains. From the tile centre a team covers up to 18.5 m in
#: the 40 s tracking run (20 s at 0.5 m/s, 20 s at 0.42), plus its 2 m half-span and the 1 m
#: ``terrain_edge_margin``; on the 10 m training tiles it reaches the grid's edge in about 10 s.
EXPERIMENT_TILE_M = 44.0
TILE_SIZE = "model.terrain.tile_size"


def terrain(kind: str, **fields) -> dict:
    """Two difficulty rows, every world on row 1 (full height) at reset."""
    return {"model.terrain.kind": kind, "model.terrain.column_weights": "", "model.terrain.num_levels": "2",
            "curriculum.initial_max_level": "1", "curriculum.initial_min_level": "1",
            TILE_SIZE: f"{EXPERIMENT_TILE_M:g}", **{f"model.terrain.{k}": f"{v:g}" for k, v in fields.items()}}


def push(speed: float, at: float = 15.0, direction: str = "horizontal") -> dict:
    """One payload velocity impulse of ``speed`` m/s per episode at ``at`` s (random azimuth)."""
    return {"randomization.push_speed_range": f"{speed:g},{speed:g}", "randomization.push_time": f"{at:g}",
            "randomization.push_direction": direction}


#: Paper IV-A1's rough terrain: 10 cm cells, heights ~ U[-0.1, 0.1] m.
ROUGH_10CM = terrain("rough", cell_size=0.1, rough_max_height=0.1)

#: IV-A1: 10 kg on rough terrain, (0.5, 0, 0) m/s, then (0.3, 0.3, 0) from 20 s; 40 s, no push.
TRACKING = {
    "name": "tracking", "seconds": 40.0, "command": (0.5, 0.0, 0.0), "then": (0.3, 0.3, 0.0), "then_at": 20.0,
    "overrides": [NOMINAL, payload(10), ROUGH_10CM, {"episode_length": "40"}],
}

def fixed_push(speed: float, direction) -> dict:
    """Every episode's impulse: ``speed`` m/s along the world-frame ``direction``."""
    return {"randomization.push_speed_range": f"{speed:g},{speed:g}", "randomization.push_direction": "fixed",
            "randomization.push_vector": ",".join(f"{v:g}" for v in direction)}


#: IV-A2: a payload velocity impulse at 10 s while walking at (0.5, 0, 0) on flat ground; the
#: team faces +x at reset so that 45 deg is measured from its heading.
DISTURBANCES = [
    {"name": "push_horizontal_2.8_45deg", "push_velocity": (2.8 * math.cos(math.radians(45)),
                                                            2.8 * math.sin(math.radians(45)), 0.0),
     "overrides": fixed_push(2.8, (math.cos(math.radians(45)), math.sin(math.radians(45)), 0.0))},
    {"name": "push_down_2.0", "push_velocity": (0.0, 0.0, -2.0), "overrides": fixed_push(2.0, (0.0, 0.0, -1.0))},
]
DISTURBANCE_RUN = {
    "seconds": 20.0, "command": (0.5, 0.0, 0.0),
    "overrides": [NOMINAL, push(0.0, at=10.0), {"randomization.spawn_yaw": "false", "episode_length": "20"}],
}

#: The generalization grid, one factor at a time around :data:`NOMINAL`. Values: label -> overrides.
GRID_FACTORS = {
    "payload_mass_kg": {5: payload(5), 15: payload(15), 30: payload(30), 45: payload(45)},
    "friction": {0.3: friction(0.3), 0.6: friction(0.6), 1.25: friction(1.25)},
    "terrain": {"flat": {}, "rough": ROUGH_10CM, "stairs_7cm": terrain("stairs", stair_max_height=0.07),
                "stairs_10cm": terrain("stairs", stair_max_height=0.10)},  # 10 cm: above the trained 7 cm
    # one impulse at 15 s of the 30 s episode (the env pushes once per episode)
    "push_speed_mps": {0: push(0.0), 1.5: push(1.5), 3.5: push(3.5)},
}
#: Factor pairs run as a full product (a heat map each).
GRID_PAIRS = [("payload_mass_kg", "friction")]
#: Each factor's value at :data:`NOMINAL` (a cell lists every factor's value, named or not).
NOMINAL_VALUES = {"payload_mass_kg": 15, "friction": 0.8, "terrain": "flat", "push_speed_mps": 0}
GRID_RUN = {"seconds": 30.0, "command": (0.5, 0.0, 0.0)}


def grid_cells(factors: dict = GRID_FACTORS, pairs: list = GRID_PAIRS) -> list[dict]:
    """The grid's cells: the nominal one, each factor's values one at a time, then each pair's
    product. A cell: ``{"label", "factors": {name: value} for every factor, "overrides": [dicts]}``;
    a cell whose overrides equal an earlier one's is not run twice."""
    cells, seen = [], set()

    def add(chosen: dict):
        overrides = [NOMINAL, *(factors[name][value] for name, value in chosen.items())]
        key = tuple(sorted(merged(overrides).items()))
        if key in seen:
            return
        seen.add(key)
        label = ", ".join(f"{k}={v}" for k, v in chosen.items()) or "nominal"
        cells.append({"label": label, "factors": NOMINAL_VALUES | chosen, "overrides": overrides})

    add({})
    for name, values in factors.items():
        for value in values:
            add({name: value})
    for a, b in pairs:
        for va, vb in itertools.product(factors[a], factors[b]):
            add({a: va, b: vb})
    return cells


#: ``--quick``: a smoke test of every experiment, each compile of the env costing seconds on a
#: CPU: all times shrink to ``seconds`` for the longest run, one push, one grid cell.
QUICK = {"seconds": 0.6, "worlds": 4, "disturbances": 1, "cells": ["payload_mass_kg=45, friction=0.3"]}


def merged(overrides: list[dict]) -> dict:
    out = {}
    for o in overrides:
        out |= o
    return out
