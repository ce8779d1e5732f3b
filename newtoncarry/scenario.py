"""Runnable scenarios: one ``EnvConfig`` per (team size, terrain), built with ``replace``.

``scenario(robots=4, terrain="rough")`` is the paper's setting (4 robots, rough cells up
to 0.1 m, 15 +- 10 kg payload). The training and evaluation CLIs build their
environments here, and write the arguments into the run folder so that a checkpoint can
always be replayed on the environment it was trained on.
"""

from __future__ import annotations

import json
import os

from newtoncarry.config import EnvConfig, ModelConfig, SimConfig, TeamConfig, TerrainConfig
from newtoncarry.overrides import apply_overrides, replace

SCENARIO_FILE = "scenario.json"


def scenario(robots: int = 2, terrain: str = "flat", envs: int = 8, device: str | None = None,
             terrain_levels: int | None = None, payload_mass: float = 15.0,
             overrides: dict | None = None) -> EnvConfig:
    """The environment config of one scenario. Non-flat terrains get 10 difficulty rows
    (fewer for small CPU runs), flat ground a single row. ``overrides`` maps dotted
    ``EnvConfig`` paths to values (``{"rewards.tracking_sigma": "0.25"}``), applied last."""
    levels = terrain_levels if terrain_levels is not None else (1 if terrain == "flat" else 10)
    model = ModelConfig(
        team=TeamConfig(num_robots=robots, payload_mass=payload_mass),
        terrain=TerrainConfig(kind=terrain, num_levels=levels),
        sim=SimConfig(device=device),
        num_worlds=envs,
    )
    return apply_overrides(replace(EnvConfig(), model=model), overrides or {})


def save_scenario(out_dir: str, **kwargs) -> None:
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, SCENARIO_FILE), "w") as f:
        json.dump(kwargs, f, indent=2)


def load_scenario(run_dir: str, **overrides) -> tuple[dict, EnvConfig]:
    """The run's scenario arguments and config; a mixed-size run's arguments list its team
    sizes (``"robots": [2, 3, 4, 6]``), its config is the smallest size's."""
    with open(os.path.join(run_dir, SCENARIO_FILE)) as f:
        kwargs = json.load(f) | overrides
    robots = kwargs.get("robots", 2)
    return kwargs, scenario(**dict(kwargs, robots=min(robots) if isinstance(robots, list) else robots))

