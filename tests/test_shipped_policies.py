"""The committed policies walk: each one directly under ``policies/`` (``policies/training/``
holds runs short of their bars), loaded on the CPU, carries the payload at a fixed
command (0.5 m/s forward, then 0.3 m/s sideways) and clears ``eval.walking.walks``'s bar. An
untrained policy fails the same bar (``tests/test_walking_eval.py``)."""

from __future__ import annotations

import os

import pytest

from algos.policy_file import load_policy
from eval.walking import eval_overrides, evaluate, schedule, walks
from eval.rollout import policy_env

POLICIES_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "policies")
SHIPPED = sorted(d for d in os.listdir(POLICIES_DIR) if os.path.exists(os.path.join(POLICIES_DIR, d, "policy.json")))


def test_the_walking_policies_of_the_readme_are_committed():
    assert {"n2_flat", "n4_rough", "set_mixed", "decentralized_n4"} <= set(SHIPPED)
    for name in ("n2_flat", "n4_rough", "set_mixed", "decentralized_n4"):  # trained at MuJoCo's hinge solref
        assert load_policy(os.path.join(POLICIES_DIR, name)).scenario["overrides"]["model.sim.hinge_solref"] == "0.02,1"


@pytest.mark.parametrize("name", SHIPPED)
def test_a_shipped_policy_tracks_a_fixed_command_on_the_cpu(name):
    policy = load_policy(os.path.join(POLICIES_DIR, name))
    env = policy_env(policy, envs=4, device="cpu", overrides=eval_overrides({}))
    # the policies trained before the hinges' 0.01 default (run 13) keep MuJoCo's 0.02 in their
    # scenario, and are played with the time constant they trained with
    pinned = policy.scenario["overrides"].get("model.sim.hinge_solref", "0.01,1")
    assert env.cfg.model.sim.mujoco.hinge_solref == tuple(float(v) for v in pinned.split(","))
    result = evaluate(policy, env, seconds=12.0, command_at=schedule((0.5, 0.0, 0.0), (0.0, 0.3, 0.0), 6.0, env.dt))
    assert walks(result), result
    assert result["sim_failures"] == 0.0


def test_the_set_policy_walks_at_a_team_size_it_never_saw():
    """``policies/set_mixed`` trained on N = 2, 4 and 6 (the test above plays it at N = 2); the
    same parameters carry three robots' team, a size it never saw, through the same fixed
    command."""
    policy = load_policy(os.path.join(POLICIES_DIR, "set_mixed"))
    assert policy.team_sizes == [2, 4, 6]
    env = policy_env(policy, envs=4, device="cpu", overrides=eval_overrides({}), robots=3)
    assert env.num_robots == 3 and env.action_dim == 3 * 16
    result = evaluate(policy, env, seconds=12.0, command_at=schedule((0.5, 0.0, 0.0), (0.0, 0.3, 0.0), 6.0, env.dt))
    assert walks(result), result
    assert result["sim_failures"] == 0.0
