"""One world of a policy's rollout, step by step, for the tools that replay it (``eval.export.record``,
``eval.export.video``).

A tool adds the shared flags (:func:`add_rollout_arguments`, ``eval.cli``'s), opens the policy,
a one-world environment with evaluation settings and the step count (:func:`open_rollout`; a
bad folder or ``--set`` is one ``SystemExit`` line) and runs :func:`replay`, which calls
``on_step(t, info, poses)`` after every control step with world 0's ``info`` as numpy and the
pose of every body (:func:`body_poses`).
"""

from __future__ import annotations

import argparse
from typing import Callable, Optional, Sequence

import numpy as np

from newtoncarry.logging import progress_bar

#: info entries the tools read (the rest, e.g. ``final_obs``, stays on the device)
INFO_KEYS = ("command", "payload_lin_vel", "payload_ang_vel", "payload_force", "tracking", "done")


def add_rollout_arguments(parser: argparse.ArgumentParser, seconds: float, out: str, out_help: str) -> None:
    """The flags of ``eval.cli`` less ``--worlds`` (one world is replayed)."""
    from eval.cli import Defaults, add_policy_flags

    add_policy_flags(parser, Defaults(seconds=(seconds, seconds), out=out, out_help=out_help), omit=("worlds",))


def replay_env(policy, device: Optional[str] = None, overrides: Optional[dict] = None, robots: Optional[int] = None):
    """The policy's training environment with one world, episodes starting at t = 0
    (``eval.walking.eval_overrides``), ``overrides`` on top and ``robots`` robots (default:
    the policy's); raises ``PolicyFileError`` when the policy does not fit it (``ValueError``
    for a bad override)."""
    from eval.walking import eval_overrides
    from eval.rollout import policy_env

    return policy_env(policy, 1, device, eval_overrides(overrides or {}), **({} if robots is None else {"robots": robots}))


def open_rollout(args: argparse.Namespace):
    """``(policy, env, steps)`` from the flags as ``eval.cli.parse`` gives them: the policy,
    its :func:`replay_env` and the control steps of ``--seconds``. Bad input is one
    ``SystemExit`` line."""
    from eval.cli import open_policy_env
    from eval.rollout import control_steps
    from eval.walking import eval_overrides

    policy, env = open_policy_env(args, worlds=1, overrides=eval_overrides({}))
    try:
        steps = control_steps(args.seconds, env.dt)
    except ValueError as e:
        raise SystemExit(f"{args.tool}: {e}") from None
    return policy, env, steps


def body_labels(env) -> list[str]:
    """Newton's names of one world's bodies (``robot0/base``, ..., ``payload``)."""
    return env.sim.body_labels()


def body_poses(env, world: int = 0) -> np.ndarray:
    """Every body's world pose in ``world`` now, ``[bodies, 7]`` (x, y, z, qx, qy, qz, qw)."""
    return env.sim.body_poses(world)


def replay(policy, env, steps: int, on_step: Callable[[int, dict, np.ndarray], None],
           command: Optional[Sequence[float]] = None, seed: int = 0, desc: str = "rollout",
           progress: bool = True):
    """Run ``policy`` on ``env`` for ``steps`` control steps (``eval.rollout.rollout``) and call
    ``on_step(t, info, poses)``: world 0's :data:`INFO_KEYS` and ``reward/<term>`` entries as
    numpy, and :func:`body_poses` after the step (a world that ended is already reset there)."""
    import jax

    from eval.rollout import rollout

    bar = progress_bar(total=steps, desc=desc, unit="step", enabled=progress, leave=False)

    def step(t, info, terminated, truncated):
        wanted = {k: v for k, v in info.items() if k in INFO_KEYS or k.startswith("reward/")}
        # device_get waits for the step, so the simulator's state is that step's too
        world0 = {k: np.asarray(v)[0] for k, v in jax.device_get(wanted).items()}
        on_step(t, world0, body_poses(env))
        bar.update(1)

    command_at = None if command is None else (lambda t: list(command))
    try:
        return rollout(policy, env, steps, command_at, seed, step)
    finally:
        bar.close()
