"""The simulator's public surface: importing sets nothing up, Warp is quiet once a
simulation is built, and a capturer's solver loop holds for its own calls only."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from newtoncarry.sim.bridge import SimFunctions
from newtoncarry.config import ModelConfig, SimConfig, TeamConfig
from newtoncarry.sim.simulator import TeamSim


def test_importing_initialises_nothing_and_building_a_sim_prints_no_module_loads():
    script = (
        "import newtoncarry.sim.simulator, newtoncarry.sim.bridge, newtoncarry.env\n"
        "print('imported', flush=True)\n"
        "from newtoncarry.config import ModelConfig, SimConfig, TeamConfig\n"
        "newtoncarry.sim.simulator.TeamSim(ModelConfig(team=TeamConfig(num_robots=2), num_worlds=1,"
        " sim=SimConfig(settle_time=0.0))).step()\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "NEWTONCARRY_VERBOSE"}
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600, env=env,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr
    before, after = out.stdout.split("imported\n")
    assert before == ""  # Warp prints its greeting when it initialises
    assert "load on device" not in after + out.stderr


class LoopRecordingSim(TeamSim):
    """Records which solver loop each run of the physics saw."""

    def __init__(self, cfg):
        self.loops = []
        super().__init__(cfg)

    def physics(self):
        self.loops.append(self.solver.mjw_model.opt.graph_conditional)
        super().physics()


def test_a_capturers_solver_loop_holds_for_its_own_calls_only():
    import jax.numpy as jnp

    sim = LoopRecordingSim(ModelConfig(team=TeamConfig(num_robots=2), num_worlds=1, sim=SimConfig(settle_time=0.0)))
    shared = sim.solver.mjw_model.opt
    fixed = SimFunctions(sim, conditional_loop=False)  # as graph_mode="xla" on CUDA
    assert sim.loops == [False]  # its warm-up ran the fixed loop ...
    assert shared.graph_conditional  # ... and left the shared solver as it was
    sim.loops.clear()
    fixed.step(jnp.asarray(sim.targets.numpy()), jnp.zeros((1, 3), jnp.float32))
    sim.step()
    # one graph per solver loop: each recorded (eager run, then capture) under its own setting
    assert sim.loops == [False, False, True, True]
    assert shared.graph_conditional
    with sim.solver_loop(conditional=False):
        assert not shared.graph_conditional
    assert shared.graph_conditional and np.isfinite(sim.numpy_readout()["joint_q"]).all()
