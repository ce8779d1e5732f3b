"""Issue 4 on the real environment: the training CLI runs, and a resumed run equals a
straight one (this exercises the simulator snapshot inside the checkpoint)."""

from __future__ import annotations

import os
import shutil

import jax
import numpy as np

from algos import checkpoint as ckpt
from algos import runner
from newtoncarry.env import TeamCarryEnv
from newtoncarry.scenario import scenario
from tests.toy_env import FAST_COMPILE, tiny_config

W, K = 2, 4


def _train(env, out_dir, iterations, resume=False):
    return runner.train(env, tiny_config(num_envs=W, num_steps=6), out_dir, iterations, seed=5, resume=resume,
                        checkpoint_every=K // 2, progress=False, compiler_options=FAST_COMPILE)


def test_resume_on_the_team_environment_equals_a_straight_run(tmp_path):
    # One simulator for every run: the resumed run must take its state from the checkpoint,
    # not from where the straight run left the simulator.
    env = TeamCarryEnv(scenario(robots=2, envs=W))
    start, _ = _train(env, tmp_path / "start", 0)  # the same seed's state before any update
    straight, straight_history = _train(env, tmp_path / "straight", K)
    # The split run's first half is the straight run's (same seed; each train call compiles its
    # rollout anew): resume from the straight run's checkpoint at K / 2.
    shutil.copytree(tmp_path / "straight", tmp_path / "split")
    os.remove(ckpt.checkpoint_path(tmp_path / "split" / "checkpoints", K))
    resumed, history = _train(env, tmp_path / "split", K // 2, resume=True)
    assert [h["iteration"] for h in history] == [K // 2 + 1, K]
    a, b = jax.tree_util.tree_leaves(straight.params), jax.tree_util.tree_leaves(resumed.params)
    for x, y in zip(a, b):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)
    # ... and the updates moved the parameters far beyond that tolerance (an update that did
    # nothing would leave both runs equal too)
    moved = max(float(np.max(np.abs(np.asarray(x) - np.asarray(s))))
                for x, s in zip(a, jax.tree_util.tree_leaves(start.params)))
    assert moved > 1e-4, moved
    assert ckpt.latest_checkpoint(tmp_path / "split" / "checkpoints")
    # the team env's logs carry the swing count and height next to the walking metrics: under
    # the untrained policy's noise (std 1) feet lift and land within K iterations, each swing
    # has a height (NaN only in an iteration without one), and a foot lands at most once a step
    swings = [h["swings"] for h in straight_history]
    heights = [h["walk/swing_height_m"] for h in straight_history]
    assert sum(swings) > 0.0 and all(0.0 <= n <= 4 * 2 for n in swings)
    assert all((n > 0.0) == np.isfinite(h) for n, h in zip(swings, heights))
    assert all(0.0 < h < 0.5 for h in heights if np.isfinite(h))  # above the terrain, below the hips
    # the resumed iterations stepped the simulator state the checkpoint kept: the same swings
    assert [h["swings"] for h in history] == swings[K // 2:]
