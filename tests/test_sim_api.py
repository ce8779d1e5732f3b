"""The simulator's public surface: importing sets nothing up, and Warp is quiet once a
simulation is built."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path


def test_importing_initialises_nothing_and_building_a_sim_prints_no_module_loads():
    script = (
        "import newtoncarry.sim, newtoncarry.bridge, newtoncarry.env\n"
        "print('imported', flush=True)\n"
        "from newtoncarry.config import ModelConfig, SimConfig, TeamConfig\n"
        "newtoncarry.sim.TeamSim(ModelConfig(team=TeamConfig(num_robots=2), num_worlds=1,"
        " sim=SimConfig(settle_time=0.0))).step()\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "NEWTONCARRY_VERBOSE"}
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600, env=env,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr
    before, after = out.stdout.split("imported\n")
    assert before == ""  # Warp prints its greeting when it initialises
    assert "load on device" not in after + out.stderr
