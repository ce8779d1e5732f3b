"""Issue 3: the batched environment on the CPU (Warp's cpu device, small world counts)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from newtoncarry.config import EnvConfig, ModelConfig, RandomizationConfig, CommandConfig, TeamConfig
from newtoncarry.overrides import replace
from newtoncarry.env import MixedTeamEnv, TeamCarryEnv, observation_size
from newtoncarry.mdp.metrics import ROBOTS
from newtoncarry.sim.team import team_layout


def env_config(n=2, worlds=2, **kw) -> EnvConfig:
    return EnvConfig(model=ModelConfig(team=TeamConfig(num_robots=n), num_worlds=worlds), random_initial_time=False, **kw)


@pytest.fixture(scope="module")
def env():
    return TeamCarryEnv(env_config())


@pytest.fixture(scope="module")
def step(env):
    return jax.jit(env.step)


@pytest.mark.parametrize("n", [2, 3, 6])
def test_observation_size_follows_table_two(n):
    env = TeamCarryEnv(env_config(n, worlds=1))
    _, obs = env.reset(jax.random.PRNGKey(0))
    assert observation_size(n) == 6 + 58 * n
    assert obs["proprio"].shape == (1, 6 + 58 * n)
    assert obs["height_scan"].shape == (1, n, 24, 12)
    assert obs["proprio"].size + obs["height_scan"].size == 6 + 58 * n + 288 * n
    assert obs["robots"].shape == (1, n, 58) and obs["payload"].shape == (1, 6)
    assert all(bool(jnp.all(jnp.isfinite(v))) for v in obs.values())
    # the flat vector is the shared part followed by each robot's block
    np.testing.assert_array_equal(obs["proprio"][:, 6:64], obs["robots"][:, 0])
    # every robot's hinge anchor, under its base (the team layout), and the shapes the env advertises
    np.testing.assert_allclose(obs["robot_anchor"][0, :, :2], team_layout(env.cfg.model.team))
    assert {k: obs[k].shape[1:] for k in env.observation_shapes} == env.observation_shapes


def test_commands_resample_and_push_changes_payload_velocity():
    def run(push_speed):
        cfg = env_config(commands=CommandConfig(resample_time=0.1, initial_level=4),
                         randomization=RandomizationConfig(push_time=0.06, push_speed_range=(push_speed, push_speed)))
        env = TeamCarryEnv(cfg)
        assert (env.resample_step, env.push_step) == (5, 3)
        state, _ = env.reset(jax.random.PRNGKey(1))
        push = np.asarray(state.push_velocity)
        step = jax.jit(env.step)
        commands, vel = [np.asarray(state.command)], []
        for _ in range(6):
            state, *_ = step(state, jnp.zeros((2, 32)))
            jax.block_until_ready(state)
            commands.append(np.asarray(state.command))
            vel.append(env.sim.readout.payload_vel.numpy()[:, :3].copy())  # world frame
        return push, np.array(commands), np.array(vel)

    assert EnvConfig().commands.resample_time == 20.0 and EnvConfig().randomization.push_time == 15.0
    push, commands, vel = run(1.0)
    _, commands_still, vel_still = run(0.0)
    # commands hold for 5 steps, then change (t = 5 -> resampled); the push does not alter them
    assert np.all(commands[1:5] == commands[0])
    assert np.all(np.abs(commands[5] - commands[4]).max(axis=1) > 0)
    np.testing.assert_array_equal(commands, commands_still)
    # identical until the push at t = 3 (4th step), then the payload moves along the kick;
    # the arms take up part of it within that 20 ms step
    np.testing.assert_array_equal(vel[:3], vel_still[:3])
    kick = vel[3] - vel_still[3]
    for w in range(2):
        assert np.linalg.norm(push[w]) == pytest.approx(1.0)
        cos = np.dot(kick[w], push[w]) / np.linalg.norm(kick[w])
        assert cos > 0.9
        assert 0.2 < np.linalg.norm(kick[w]) <= 1.0


def test_base_on_the_ground_terminates_that_world(env, step):
    state, _ = env.reset(jax.random.PRNGKey(2))
    # sunk 0.4 m: the bases meet the ground (at 0.3 m only the legs' contacts overflow the budget)
    spawn = jnp.array([[0.0, 0.0, -0.4, 0.0], [0.0, 0.0, 0.0, 0.0]])
    env.fns.reset(jnp.array([1, 0], jnp.int32), spawn, jnp.ones(2), jnp.full(2, 15.0))
    state, obs, reward, terminated, truncated, info = step(state, jnp.zeros((2, 32)))
    assert terminated.tolist() == [True, False] and not bool(truncated.any())
    assert info["termination/base_contact"].tolist() == [1.0, 0.0]
    assert float(info["reward/termination"][0]) < 0.0
    assert state.t.tolist() == [0, 1]  # world 0 starts a new episode
    # the standing world's hinges hold (logged per world so that training shows them)
    assert info["hinge_error_m"].shape == (2,) and 0.0 < float(info["hinge_error_m"][1]) < 0.005
    # per-robot read-outs of the step itself: the sunk base on the ground, not the reset world after it
    robots = info[ROBOTS]
    assert robots["base_contact"].shape == (2, 2) and float(robots["base_contact"][0].max()) > env.cfg.contact_threshold
    ended_z = float(robots["base_pose"][0, :, 2].mean())
    assert ended_z < float(env.sim.readout.base_pose.numpy()[0, :, 2].mean()) - 0.2  # the reset respawned it


def test_injected_nan_resets_only_that_world_and_is_counted(env, step):
    state, _ = env.reset(jax.random.PRNGKey(3))
    for _ in range(3):
        state, *_ = step(state, jnp.zeros((2, 32)))
    jax.block_until_ready(state)  # JAX dispatches asynchronously: finish before touching Warp buffers
    qd = env.sim.state_0.joint_qd.numpy().reshape(2, -1)
    qd[1, 10] = np.nan
    env.sim.state_0.joint_qd.assign(qd.reshape(-1))
    state, obs, reward, terminated, truncated, info = step(state, jnp.zeros((2, 32)))
    assert terminated.tolist() == [False, True]
    assert int(info["nan_resets"]) == 1 and int(state.nan_resets) == 1
    assert state.t.tolist() == [4, 0]
    assert all(bool(jnp.all(jnp.isfinite(v))) for v in jax.tree_util.tree_leaves((obs, reward, info)))
    state, obs, reward, *_ = step(state, jnp.zeros((2, 32)))
    assert bool(jnp.all(jnp.isfinite(reward))) and int(state.nan_resets) == 1


def test_a_diverging_world_ends_as_a_solver_failure_outside_the_walking_metrics(env, step):
    state, _ = env.reset(jax.random.PRNGKey(4))
    for _ in range(3):
        state, *_ = step(state, jnp.zeros((2, 32)))
    jax.block_until_ready(state)
    qd = env.sim.state_0.joint_qd.numpy().reshape(2, -1)
    qd[1] = 30.0  # every joint of world 1 at 30 m/s or rad/s: the blow-up seen on the GPU
    env.sim.state_0.joint_qd.assign(qd.reshape(-1))
    state, obs, reward, terminated, truncated, info = step(state, jnp.zeros((2, 32)))
    assert terminated.tolist() == [False, True]
    assert info["termination/diverged"].tolist() == [0.0, 1.0] and info["sim_failure"].tolist() == [0.0, 1.0]
    # the failed step's 30 m/s is not in the episode's error (it would add ~30^2 / 4 steps)
    assert float(info["episode/xy_vel_mse"][1]) < 1.0
    assert float(jnp.linalg.norm(info["payload_lin_vel"][1])) > env.cfg.divergence_speed


def test_fixed_seed_reproduces_the_first_50_steps():
    def run():
        env = TeamCarryEnv(env_config())
        step = jax.jit(env.step)
        state, obs = env.reset(jax.random.PRNGKey(7))
        key = jax.random.PRNGKey(11)
        out = []
        for _ in range(50):
            key, k = jax.random.split(key)
            state, obs, reward, *_ = step(state, 0.3 * jax.random.normal(k, (2, 32)))
            out.append((np.asarray(reward), np.asarray(obs["proprio"])))
        return out

    a, b = run(), run()
    for (ra, oa), (rb, ob) in zip(a, b):
        np.testing.assert_array_equal(ra, rb)
        np.testing.assert_array_equal(oa, ob)
    assert np.std([r for r, _ in a]) > 0  # the actions really moved the team


def test_mixed_team_sizes_in_one_environment():
    cfg = env_config(worlds=1)
    env = MixedTeamEnv({2: cfg, 3: replace(cfg, model=replace(cfg.model, team=TeamConfig(num_robots=3)))})
    state, obs = env.reset(jax.random.PRNGKey(0))
    assert obs[2]["proprio"].shape == (1, observation_size(2)) and obs[3]["proprio"].shape == (1, observation_size(3))
    actions = {2: jnp.zeros((1, 32)), 3: jnp.zeros((1, 48))}
    state, obs, reward, terminated, truncated, info = jax.jit(env.step)(state, actions)
    assert obs[3]["height_scan"].shape == (1, 3, 24, 12)
    assert set(reward) == {2, 3} and reward[3].shape == (1,)
    with pytest.raises(ValueError, match="builds teams of 2"):
        MixedTeamEnv({3: cfg})


def test_bad_environment_configuration_raises_value_error():
    with pytest.raises(ValueError, match="payload_mass_range"):
        TeamCarryEnv(env_config(randomization=RandomizationConfig(payload_mass_range=(-5.0, 25.0))))


def test_a_fixed_push_direction_gives_every_world_the_same_impulse():
    # the disturbance experiments' impulse (eval.conditions.fixed_push): speed x normalized vector
    rc = RandomizationConfig(push_direction="fixed", push_vector=(0.0, 3.0, -4.0), push_speed_range=(2.0, 2.0))
    state, _ = TeamCarryEnv(env_config(randomization=rc)).reset(jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.asarray(state.push_velocity), [[0.0, 1.2, -1.6]] * 2, atol=1e-6)
    with pytest.raises(ValueError, match="push_vector must be a non-zero"):
        TeamCarryEnv(env_config(randomization=replace(rc, push_vector=(0.0, 0.0, 0.0))))


def test_terrain_bounds_are_the_grid_edge_less_the_margin():
    from newtoncarry.config import TerrainConfig
    from newtoncarry.mdp.terminations import left_terrain, terrain_bounds
    from newtoncarry.sim.terrain import build_terrain

    grid = build_terrain(TerrainConfig(kind="rough", num_levels=2))
    lo, hi = np.asarray(terrain_bounds(grid, 1.0))
    ny, nx = grid.heights.shape
    assert np.allclose(lo, np.asarray(grid.origin) + 1.0, atol=1e-5)
    assert np.allclose(hi, np.asarray(grid.origin) + grid.spacing * np.array([nx - 1, ny - 1]) - 1.0, atol=1e-5)
    center = grid.tile_centers[0, 0]
    payload = np.tile(np.r_[center, 0.5, 0, 0, 0, 1], (3, 1)).astype(np.float32)  # [W = 3, 7]
    bases = np.tile(payload[:, None], (1, 2, 1))  # [W, N = 2, 7]
    bases[1, 1, 0] = hi[0] + 0.01  # world 1: one base past the high x bound
    payload[2, 1] = lo[1] - 0.01  # world 2: the payload past the low y bound
    ro = {"payload_pose": jnp.asarray(payload), "base_pose": jnp.asarray(bases)}
    assert left_terrain(ro, terrain_bounds(grid, 1.0)).tolist() == [False, True, True]
    assert left_terrain(ro, None).tolist() == [False] * 3  # a ground plane has no edge
    with pytest.raises(ValueError, match="spawn pads off the terrain"):
        terrain_bounds(grid, 5.0)


def test_a_team_past_the_terrain_edge_is_truncated_not_terminated(env):
    from newtoncarry.mdp.metrics import LEFT_TERRAIN

    edged = TeamCarryEnv(env.cfg, sim=env.sim)
    # a box that the spawn tile's centre lies outside of: every world is off the terrain
    edged.terrain_bounds = jnp.asarray(np.asarray(env.tile_centers[0, 0]) + np.array([[1.0, 1.0], [50.0, 50.0]]),
                                       jnp.float32)
    state, _ = edged.reset(jax.random.PRNGKey(5))
    state, obs, reward, terminated, truncated, info = jax.jit(edged.step)(state, jnp.zeros((env.num_envs, env.action_dim)))
    W = env.num_envs
    assert truncated.tolist() == [True] * W and terminated.tolist() == [False] * W
    assert info[LEFT_TERRAIN].tolist() == [1.0] * W and state.t.tolist() == [0] * W
    assert env.terrain_bounds is None  # the default flat grid is a ground plane


def test_a_dropped_env_frees_its_simulation():
    """Warp keeps every registered JAX callable for the life of the process; a tool that builds
    env after env (the evaluation suite: one per condition) must not keep every simulation."""
    import gc
    import weakref

    env = TeamCarryEnv(env_config(worlds=1))
    state, _ = env.reset(jax.random.PRNGKey(0))
    sim, fns = weakref.ref(env.sim), env.fns
    del env, state
    gc.collect()
    assert sim() is None
    with pytest.raises(Exception, match="simulation of these JAX entry points was freed"):
        jax.block_until_ready(fns.step(jnp.zeros((1, 2, 16), jnp.float32), jnp.zeros((1, 3), jnp.float32)))
    # nor do the callables Warp keeps hold the entry points (with the GPU's scratch arena, its blocks)
    entry_points = weakref.ref(fns)
    del fns
    gc.collect()
    assert entry_points() is None
