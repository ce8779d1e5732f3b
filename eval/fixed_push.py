"""An environment whose every episode gets the same payload push (a fixed world-frame velocity).

The env samples each episode's push speed from ``randomization.push_speed_range`` and its
direction at random (horizontal azimuth or sphere); the disturbance experiments of
``eval.suite`` need one given direction (2.8 m/s at 45 deg, 2 m/s straight down). Rather
than a new env option, :class:`FixedPush` overwrites the sampled ``push_velocity`` of the
env state after every reset and step; the push still happens at ``randomization.push_time``.
"""

from __future__ import annotations


class FixedPush:
    """``env`` with every episode's push set to ``velocity`` [m/s, world frame]; everything
    else is the wrapped env's (``scenarios.play.rollout`` takes it as it is)."""

    def __init__(self, env, velocity):
        import jax.numpy as jnp

        self.env = env
        self.velocity = jnp.broadcast_to(jnp.asarray(velocity, jnp.float32), (env.num_envs, 3))

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, key):
        state, obs = self.env.reset(key)
        return state._replace(push_velocity=self.velocity), obs

    def step(self, state, action):
        state, *rest = self.env.step(state, action)
        return (state._replace(push_velocity=self.velocity), *rest)
