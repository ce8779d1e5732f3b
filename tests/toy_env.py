"""Tiny pure-JAX multi-robot env following the newtoncarry env protocol (for tests only).

N point masses ("robots") in the plane must move at a commanded team velocity. Each robot uses
the first 2 of its 16 action entries as a velocity target (the other 14 are ignored):
    v' = 0.5 v + 0.5 clip(a[:2], -2, 2),  p' = p + dt v'
    reward = mean_robots exp(-|v' - v_cmd|²)
Termination: any robot leaves the box |p|_inf > arena. Truncation: time limit.
Observations have the real env's shapes (``ToyTeamEnv`` adds the set networks' per-robot views,
``ToyMixedEnv`` holds several team sizes):
    proprio     [W, 6 + 58N] = [cmd_x, cmd_y, 0, 0, 0, -1, N x (p(2), v(2), zeros(54))]
    height_scan [W, N, 24, 12] = a smooth height field sampled around each robot
    extra       [W, N, 3]     (a key the networks must ignore)
Auto-reset with ``info["final_obs"]``; ``save_state`` / ``restore_state`` round-trip numpy.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_GRID_X = np.linspace(-1.2, 1.2, 24, dtype=np.float32)
_GRID_Y = np.linspace(-0.6, 0.6, 12, dtype=np.float32)

#: XLA options for test jits: LLVM -O0 compiles these small CPU programs several times
#: faster, and compile time (not run time) dominates the tests.
FAST_COMPILE = {"xla_backend_optimization_level": 0}

#: For a toy PPO loop run for many iterations: ``tests/conftest.py`` turns XLA's MLIR fusion
#: emitters off for the whole run (they halve the compile time of the one-shot programs), but
#: the toy rollout and update then run 3x slower, which costs a 16-iteration run more than it saves.
MANY_ITERATIONS = FAST_COMPILE | {"xla_cpu_use_fusion_emitters": True}


#: ``--ppo-set`` overrides of the CLIs (eval.perf.bench, eval.perf.profile_iteration) for a tiny PPO
#: iteration: small networks, 4 steps, 2 epochs x 2 minibatches.
TINY_PPO_SET = ["hidden_sizes=32,32", "latent_dim=8", "conv_channels=4,8", "num_steps=4", "num_minibatches=2",
                "update_epochs=2"]


def fast_jit(fun, **kwargs):
    return jax.jit(fun, compiler_options=FAST_COMPILE, **kwargs)


class ToyCarryEnv:
    def __init__(self, num_envs=16, num_robots=2, episode_length=32, dt=0.1, arena=2.5):
        self.num_envs = num_envs
        self.num_robots = num_robots
        self.action_dim = 16 * num_robots
        self.episode_length = episode_length
        self.dt = dt
        self.arena = arena

    def _fresh(self, key):
        w, n = self.num_envs, self.num_robots
        k_cmd, k_pos = jax.random.split(key)
        return {
            "pos": jax.random.uniform(k_pos, (w, n, 2), minval=-0.5, maxval=0.5),
            "vel": jnp.zeros((w, n, 2)),
            "cmd": jax.random.uniform(k_cmd, (w, 2), minval=-1.0, maxval=1.0),
            "t": jnp.zeros((w,), jnp.int32),
            "ep_return": jnp.zeros((w,)),
        }

    def _obs(self, s):
        w, n = self.num_envs, self.num_robots
        head = jnp.concatenate(
            [s["cmd"], jnp.zeros((w, 1)), jnp.broadcast_to(jnp.array([0.0, 0.0, -1.0]), (w, 3))],
            axis=-1,
        )
        robots = jnp.concatenate([s["pos"], s["vel"], jnp.zeros((w, n, 54))], axis=-1)
        px = s["pos"][..., 0, None, None] + _GRID_X[:, None]
        py = s["pos"][..., 1, None, None] + _GRID_Y[None, :]
        return {
            "proprio": jnp.concatenate([head, robots.reshape(w, n * 58)], axis=-1),
            "height_scan": 0.1 * jnp.sin(2.0 * px) * jnp.cos(2.0 * py),
            "extra": jnp.ones((w, n, 3)),
        }

    def reset(self, key):
        key, sub = jax.random.split(key)
        state = dict(self._fresh(sub), key=key)
        return state, self._obs(state)

    def step(self, state, action):
        w, n = self.num_envs, self.num_robots
        a = jnp.clip(action.reshape(w, n, 16)[..., :2], -2.0, 2.0)
        vel = 0.5 * state["vel"] + 0.5 * a
        pos = state["pos"] + self.dt * vel
        err = vel - state["cmd"][:, None, :]
        reward = jnp.mean(jnp.exp(-jnp.sum(err**2, axis=-1)), axis=-1)
        t = state["t"] + 1
        terminated = jnp.any(jnp.abs(pos) > self.arena, axis=(1, 2))
        truncated = (t >= self.episode_length) & ~terminated
        done = terminated | truncated
        nxt = dict(state, pos=pos, vel=vel, t=t, ep_return=state["ep_return"] + reward)
        final_obs = self._obs(nxt)
        key, sub = jax.random.split(state["key"])
        fresh = self._fresh(sub)
        new = {
            k: jnp.where(done.reshape((w,) + (1,) * (v.ndim - 1)), fresh[k], v)
            for k, v in nxt.items()
            if k != "key"
        }
        new["key"] = key
        info = {
            "final_obs": final_obs,
            "reward/tracking": reward,
            "episode/return": nxt["ep_return"],
            "episode/length": t.astype(jnp.float32),
            "per_robot_thing": jnp.zeros((w, n)),  # not [W]: must be ignored by the metrics
            "log": {"curriculum/level": jnp.float32(0.5)},
        }
        return new, self._obs(new), reward, terminated, truncated, info

    def save_state(self, state):
        return {k: np.asarray(v) for k, v in state.items()}

    def restore_state(self, saved):
        return {k: jnp.asarray(v) for k, v in saved.items()}


class ToyTeamEnv(ToyCarryEnv):
    """The toy env with the real env's per-robot views (payload, robots, robot_anchor)."""

    def _obs(self, s):
        obs = super()._obs(s)
        w, n = self.num_envs, self.num_robots
        i = np.arange(n)
        anchor = np.stack([0.5 * (i - (n - 1) / 2), 0.2 * (-1.0) ** i, np.full(n, -0.025)], axis=-1)
        return dict(obs, payload=obs["proprio"][:, :6], robots=obs["proprio"][:, 6:].reshape(w, n, 58),
                    robot_anchor=jnp.broadcast_to(jnp.asarray(anchor, jnp.float32), (w, n, 3)))


class ToyMixedEnv:
    """Toy teams of several sizes side by side, as ``newtoncarry.env.MixedTeamEnv`` holds them
    (``envs``: ``{N: env}``, increasing N)."""

    def __init__(self, sizes=(2, 3), num_envs=4, **kwargs):
        self.envs = {n: ToyTeamEnv(num_envs=num_envs, num_robots=n, **kwargs) for n in sorted(sizes)}


def tiny_config(num_envs=16, **overrides):
    """A ``PPOConfig`` with the paper's layer structure but small widths (fast CPU tests)."""
    from algos.ppo_config import PPOConfig

    kw = dict(
        num_envs=num_envs,
        num_steps=8,
        num_minibatches=2,
        update_epochs=2,
        hidden_sizes=(32, 32),
        latent_dim=8,
        conv_channels=(4, 8),
        # std 1.0: the toy task needs wide exploration to learn in a few iterations, and the
        # rollout tests need the noise to topple a real team within a few steps.
        init_log_std=0.0,
    )
    kw.update(overrides)
    return PPOConfig.from_flat(**kw)
