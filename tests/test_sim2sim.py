"""Sim-to-sim in plain MuJoCo (``eval.sim2sim``, ``newtoncarry.sim.mujoco_cpu``): the same
observations as the env on the same state, a shipped policy walks there and an untrained one does
not, and the user's mistakes are one line."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import write_tiny_policy

pytestmark = pytest.mark.slow

FLAT_15KG = {"model.team.payload_mass": "15", "randomization.payload_mass_range": "15,15",
             "randomization.friction_range": "0.8,0.8", "randomization.push_speed_range": "0,0"}


@pytest.fixture(scope="module")
def n2_policy():
    from algos.policy_file import load_policy

    return load_policy("policies/n2_flat")


def test_mujoco_observations_equal_the_envs_on_the_same_state():
    """One Newton state (after a few steps of random actions) written into MuJoCo's qpos/qvel
    gives the env's observation vector within float32 tolerance, every term."""
    import jax

    from newtoncarry.env import TeamCarryEnv
    from newtoncarry.mdp import observations
    from newtoncarry.scenario import scenario
    from newtoncarry.sim.mujoco_cpu import MujocoTeam

    env = TeamCarryEnv(scenario(robots=2, envs=1, device="cpu", overrides=FLAT_15KG | {
        "random_initial_time": "false"}))
    state, obs = jax.jit(env.reset)(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    rng = np.random.default_rng(0)
    for _ in range(5):
        state, obs, *_ = step(state, rng.uniform(-0.5, 0.5, (1, env.action_dim)).astype(np.float32))
    data = env.sim.solver.mjw_data
    qpos, qvel = data.qpos.numpy().reshape(1, -1)[0], data.qvel.numpy().reshape(1, -1)[0]
    assert np.abs(qvel).max() > 0.01  # a moving state, not the rest pose

    team = MujocoTeam(env.cfg, 1)
    team.set_state(0, qpos, qvel)
    ro = team.readout()
    mine = observations.observe(observations.ObsInputs(ro, np.asarray(state.command), np.asarray(state.actions),
                                                       team.default_q.astype(np.float32), team.anchors, env.cfg, np))
    for key in env.observation_shapes:
        np.testing.assert_allclose(mine[key], np.asarray(obs[key]), atol=2e-4, rtol=1e-4, err_msg=key)


@pytest.mark.parametrize("geoms", ["boxes", "hfield"])
def test_exported_terrain_lies_where_the_terrain_samples_are(geoms):
    """The exported rough terrain (cells as boxes, or one heightfield): MuJoCo's ray onto it hits
    the terrain's own height at cell centres near the spawn tiles."""
    import mujoco

    from newtoncarry.scenario import scenario
    from newtoncarry.sim.mujoco_cpu import MujocoTeam

    cfg = scenario(robots=2, terrain="rough", envs=1, device="cpu", terrain_levels=2,
                   overrides={"model.terrain.tile_size": "8", "curriculum.initial_min_level": "1",
                              "curriculum.initial_max_level": "1"})  # row 1: full-height cells
    team = MujocoTeam(cfg, 1, geoms, reach=4.0)  # past the 4.4 m flat spawn pad
    team.reset(0, [500.0, 500.0, 0.0, 0.0], 0.8, 15.0)  # the team far off, out of the rays' way
    grid, d = team.grid, team.datas[0]
    cells, corner, edge = grid.cells()
    rng = np.random.default_rng(1)
    (x0, y0), (x1, y1) = team.region
    j = rng.integers(int((x0 - corner[0]) / edge) + 1, int((x1 - corner[0]) / edge) - 1, 200)
    i = rng.integers(int((y0 - corner[1]) / edge) + 1, int((y1 - corner[1]) / edge) - 1, 200)
    x, y = corner[0] + (j + 0.5) * edge, corner[1] + (i + 0.5) * edge  # cell centres
    assert np.ptp(cells[i, j]) > 0.05
    geomid = np.zeros(1, np.int32)
    for xi, yi, h in zip(x, y, grid.height_at(x, y)):
        dist = mujoco.mj_ray(team.models[0], d, np.array([xi, yi, 2.0]), np.array([0.0, 0.0, -1.0]), None, 1, -1,
                             geomid)
        assert abs((2.0 - dist) - h) < 1e-3


def _walk(policy, path, seconds: float = 5.0):
    """``policy``'s ONNX actor on 2 MuJoCo worlds at 0.5 m/s forward for ``seconds``."""
    import onnx

    from eval.export.onnx import OnnxActor, actor_model
    from eval.rollout import policy_config
    from eval.sim2sim import run
    from eval.walking import eval_overrides, schedule

    cfg = policy_config(policy, 2, "cpu", eval_overrides(FLAT_15KG))
    onnx.save(actor_model(policy), str(path))
    actor = OnnxActor(str(path), policy, cfg.model.team.num_robots)
    return run(policy, cfg, actor, seconds, 2, schedule((0.5, 0.0, 0.0), dt=0.02))


def _up_and_moving(result) -> bool:
    return result["survival"] == 1.0 and result["distance_ratio"] > 0.5 \
        and result["xy_vel_rmse"] < 0.5 * result["xy_vel_rmse_motionless"]


def test_shipped_policy_walks_in_mujoco_and_an_untrained_one_does_not(n2_policy, tmp_path):
    from algos.policy_file import load_policy

    trained = _walk(n2_policy, tmp_path / "trained.onnx")
    assert _up_and_moving(trained), trained
    assert trained["max_hinge_error_m"] < 0.02
    untrained = _walk(load_policy(write_tiny_policy(tmp_path / "untrained", robots=2)), tmp_path / "untrained.onnx")
    assert not _up_and_moving(untrained), untrained


def test_wrong_team_size_or_onnx_file_is_one_line(n2_policy, tmp_path, capsys):
    import onnx

    from eval.export.onnx import actor_model
    from eval.sim2sim import main

    with pytest.raises(SystemExit) as e:
        main(["--policy", "policies/n2_flat", "--set", "model.team.num_robots=3", "--seconds", "1"])
    assert "\n" not in str(e.value) and "N = 2" in str(e.value)

    other = tmp_path / "n2.onnx"
    onnx.save(actor_model(n2_policy), str(other))
    with pytest.raises(SystemExit) as e:
        main(["--policy", "policies/n4_rough", "--onnx", str(other), "--seconds", "1"])
    assert "\n" not in str(e.value) and "not exported from policies/n4_rough" in str(e.value)

    junk = tmp_path / "junk.onnx"
    junk.write_text("not a model")
    with pytest.raises(SystemExit) as e:
        main(["--policy", "policies/n2_flat", "--onnx", str(junk), "--seconds", "1"])
    assert "\n" not in str(e.value) and "not a readable ONNX file" in str(e.value)


def test_set_and_decentralized_exports_match_jax(tmp_path):
    """jax2onnx's set actor (one file per N) and the decentralized one-robot actor with its team
    wrapper give JAX's actions in onnxruntime."""
    import onnx

    from algos.policy_file import load_policy
    from eval.export.onnx import OnnxActor, actor_model, max_abs_diff
    from newtoncarry.mdp.observations import observation_shapes

    rng = np.random.default_rng(0)
    for name, n in (("set_mixed", 3), ("decentralized_n4", 4)):
        policy = load_policy(f"policies/{name}")
        model = actor_model(policy, num_robots=n if name == "set_mixed" else None)
        path = str(tmp_path / f"{name}.onnx")
        onnx.save(model, path)
        obs = {k: rng.normal(size=(4, *s)).astype(np.float32) for k, s in observation_shapes(n).items()}
        assert max_abs_diff(policy, OnnxActor(path, policy, n), obs) < 1e-4
    with pytest.raises(ValueError, match="N = 2..6"):
        actor_model(load_policy("policies/set_mixed"), num_robots=7)
