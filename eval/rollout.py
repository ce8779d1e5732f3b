"""Rolling a policy out: its training environment, the steps of a duration, and a deterministic
rollout loop that every evaluation builds on (``eval.walking``, ``eval.suite``, the exporters)."""

from __future__ import annotations

from typing import Callable, Optional, Sequence


def policy_config(policy, envs: int, device: Optional[str] = None, overrides: Optional[dict] = None,
                  **scenario_changes):
    """The ``EnvConfig`` of the policy's training environment with ``envs`` worlds (``overrides``:
    dotted EnvConfig paths, applied after the policy's own); a policy for another team size is
    a ``PolicyFileError``."""
    import numpy as np

    from newtoncarry.mdp.observations import observation_shapes
    from newtoncarry.scenario import scenario

    kwargs = policy.scenario | scenario_changes | {"envs": envs, "device": device}
    kwargs["overrides"] = dict(kwargs.get("overrides") or {}) | dict(overrides or {})
    cfg = scenario(**kwargs)
    shapes = observation_shapes(cfg.model.team.num_robots)
    policy.check_observations({k: np.zeros((1, *shape)) for k, shape in shapes.items()})
    return cfg


def policy_env(policy, envs: int, device: Optional[str] = None, overrides: Optional[dict] = None,
               **scenario_changes):
    """The policy's training environment with ``envs`` worlds (``policy_config``; a policy for
    another team size is refused before the simulator is built)."""
    from newtoncarry.env import TeamCarryEnv

    return TeamCarryEnv(policy_config(policy, envs, device, overrides, **scenario_changes))


def control_steps(seconds: float, dt: float) -> int:
    """The control steps in ``seconds`` (``ValueError`` for less than one)."""
    steps = int(round(seconds / dt))
    if steps < 1:
        raise ValueError(f"{seconds} s is shorter than one control step ({dt} s)")
    return steps


def rollout(policy, env, steps: int, command_at: Optional[Callable[[int], Optional[Sequence[float]]]] = None,
            seed: int = 0, on_step: Optional[Callable] = None):
    """Run ``policy`` deterministically for ``steps`` control steps of ``env``.

    ``command_at(t)`` gives the command for step t (``None``: the env's own). ``on_step(t,
    info, terminated, truncated)`` sees every step's ``info`` (device arrays).
    """
    import jax

    state, obs = jax.jit(env.reset)(jax.random.PRNGKey(seed))
    policy.check_observations(obs)
    act = policy.actor(deterministic=True)
    step = jax.jit(env.step)
    set_command = jax.jit(env.with_command)
    for t in range(steps):
        command = command_at(t) if command_at is not None else None
        if command is not None:
            state, obs = set_command(state, obs, command)
        state, obs, _, terminated, truncated, info = step(state, act(obs))
        if on_step is not None:
            on_step(t, info, terminated, truncated)
    return state
