"""The iteration profiler runs on the CPU at a tiny size (N = 2, W = 2, tiny networks, one
repeat), reports every piece, and sees no compilation in steady-state iterations."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import eval.perf.kernel_times as kernel_times

import eval.perf.profile_iteration as profile_iteration
from tests.toy_env import FAST_COMPILE, TINY_PPO_SET as TINY

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_compilation_counter_sees_a_new_program_and_not_a_cached_one():
    f, x = jax.jit(lambda x: x * 3.0 + 1.0), np.ones(3, np.float32)  # numpy: no eager program
    with profile_iteration.count_compilations() as counts:
        f(x).block_until_ready()
        f(x + 1.0).block_until_ready()
    assert counts == {"backend_compiles": 1, "jaxpr_traces": 1}


def test_cost_analysis_counts_a_matmuls_flops_and_bytes():
    a, b = np.ones((8, 16), np.float32), np.ones((16, 4), np.float32)
    cost = profile_iteration.cost_analysis(jax.jit(lambda a, b: a @ b).lower(a, b).compile())
    assert cost["flops"] == 2 * 8 * 16 * 4 and cost["bytes accessed"] == 4 * (8 * 16 + 16 * 4 + 8 * 4)


REPEATS = 2


@pytest.fixture(scope="module")
def cpu_profile(tmp_path_factory):
    """A fresh profile of the tiny team on the CPU and the seconds its call took (timed here)."""
    path = tmp_path_factory.mktemp("profile") / "profile.json"
    argv = ["--robots", "2", "--worlds", "2", "--device", "cpu", "--repeats", str(REPEATS), "--json", str(path)]
    t0 = time.perf_counter()
    profile_iteration.main(argv + [a for s in TINY for a in ("--ppo-set", s)], compiler_options=FAST_COMPILE)
    return json.loads(path.read_text()), time.perf_counter() - t0


def test_profile_json_has_every_piece_positive_and_no_steady_state_compilation(cpu_profile):
    out, wall_s = cpu_profile
    assert out["command"].startswith("python -m eval.perf.profile_iteration --robots 2 --worlds 2")
    assert out["device"].startswith("cpu") and out["versions"]["jax"] and out["robots"] == out["worlds"] == 2
    assert out["ppo"]["network"]["hidden_sizes"] == [32, 32] and out["ppo"]["update_epochs"] == 2  # --ppo-set reached it
    for section in ("iteration", "rollout", "update", "host_syncs", "shares", "apart"):
        for key, value in out[section].items():
            assert value > 0, (section, key, value)
    assert out["recompilations"] == {"steady_state_iterations": REPEATS, "backend_compiles": 0, "jaxpr_traces": 0}
    # the sizes --ppo-set asked for: T = 4 steps of W = 2 worlds, 2 epochs x 2 minibatches
    it = out["iteration"]
    assert out["rollout"]["steps"] == 4 and out["update"]["minibatches"] == 4
    assert it["samples_per_iteration"] == 4 * 2
    # the pieces of an iteration add up to at most the iteration, and every timed second passed
    # within the call (timed here): the build, the compiling iteration and the timed ones at least
    assert it["rollout_s"] + it["update_s"] + it["host_reads_s"] <= it["iteration_s"] * (1 + 1e-9)
    assert out["build_s"] + it["first_iteration_s"] + REPEATS * it["iteration_s"] < wall_s
    # the rate over rollout + update is at least the rate over the whole iteration, or the call
    assert it["samples_per_s"] * it["iteration_s"] >= it["samples_per_iteration"] * (1 - 1e-9)
    assert it["samples_per_s"] > REPEATS * it["samples_per_iteration"] / wall_s
    # the runner's reads: rollout metrics, the iteration counter, update metrics
    assert out["host_syncs"]["transfers_per_iteration"] == 3 and out["host_syncs"]["arrays_per_iteration"] > 3


def test_the_profiles_shares_are_parts_of_their_wholes(cpu_profile):
    """Pieces timed as programs of their own are no part of the fused rollout and update (their
    lone gradients' sum has exceeded the update on every device), so each is a share of its
    pieces' sum and that sum is set against the whole apart from the shares."""
    out, _ = cpu_profile
    shares, apart = out["shares"], out["apart"]
    assert {f"{k}_of_update_pieces" for k in profile_iteration.UPDATE_PIECES} <= shares.keys()
    assert {f"{k}_of_rollout_pieces" for k in profile_iteration.ROLLOUT_PIECES} <= shares.keys()
    # the physics is one part of the env step, both T-step scans of the same actions from the same
    # state: within two medians' noise on a shared CPU of it
    assert 0.0 < shares.pop("physics_of_env_step") < 1.25
    assert all(0.0 < v <= 1.0 for v in shares.values()), shares
    assert {"update_pieces_over_update", "rollout_pieces_over_rollout"} <= set(apart)
    assert all(0.0 < v < math.inf for v in apart.values()), apart


UPDATE_ONLY_SCRIPT = """
import json, sys
for name in ("warp", "newton", "mujoco", "mujoco_warp"):
    sys.modules[name] = None  # the GPU machine before its simulation stack is installed
import eval.perf.kernel_times as kernel_times
import eval.perf.profile_iteration as profile_iteration
from tests.toy_env import FAST_COMPILE, TINY_PPO_SET
argv = ["--update-only", "--policy", "policies/n2_flat", "--worlds", "2", "--repeats", "1", "--kernels", "3",
        "--json", sys.argv[1], "--keep-trace", sys.argv[1] + ".trace.json.gz"]
profile_iteration.main(argv + [a for s in TINY_PPO_SET for a in ("--ppo-set", s)], compiler_options=FAST_COMPILE)
"""


def test_update_only_times_the_update_without_the_simulator(tmp_path):
    """``--update-only`` imports no simulator package and times the update of a batch shaped
    like the policy's (N = 2: proprio 6 + 58 x 2, the scans [2, 24, 12]); ``--kernels 3`` adds
    the top 3 ops of the minibatch gradient and of the scan CNNs' gradient from a profiler trace,
    and ``--keep-trace`` keeps the gradient's trace and HLO, which ``eval.perf.kernel_times`` reads
    offline into the same table."""
    path = tmp_path / "update.json"
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", UPDATE_ONLY_SCRIPT, str(path)], cwd=REPO, capture_output=True,
                          text=True, timeout=300)
    wall_s = time.perf_counter() - t0
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(path.read_text())
    assert out["update_only"] and out["robots"] == 2 and "rollout" not in out and out["graph_mode"] is None
    assert out["ppo"]["network"]["hidden_sizes"] == [32, 32]  # the policy's config, then --ppo-set
    kernels = {k: out["update"].pop(k) for k in ("minibatch_grad_kernels", "scan_encoders_grad_kernels")}
    for key, value in out["update"].items():
        assert value > 0, (key, value)
    for key, k in kernels.items():
        assert k["repeats"] == 1 and 1 <= len(k["ops"]) <= 3 and "note" not in k, (key, k)
        for op in k["ops"]:
            assert op["s_per_call"] > 0 and op["calls_per_call"] >= 1 and 0 < op["share"] <= 1 and op["hlo"], (key, op)
        # the top ops are part of the traced call, the rest is what they leave of it
        assert sum(op["s_per_call"] for op in k["ops"]) <= k["traced_s_per_call"] * (1 + 1e-9)
        assert 0 <= k["other_s_per_call"] <= k["traced_s_per_call"]
    assert any("ScanEncoders" in (op["op_name"] or "") for op in kernels["scan_encoders_grad_kernels"]["ops"])
    # the CNNs' gradient timed alone (two sets: the actor's and the critic's), and its part of the whole
    upd = out["update"]
    assert upd["scan_encoders_sets"] == 2 and 0 < upd["scan_encoders_grad_s"] < math.inf
    # XLA's count of the CNNs' gradient is part of its count of the whole gradient's
    assert 0 < upd["scan_encoders_grad_flops"] <= upd["minibatch_grad_flops"]
    assert 0 < out["shares"]["scan_encoders_of_grad_flops"] <= 1
    # and the part of the traced gradient's op time in the encoders' ops
    scope = kernels["minibatch_grad_kernels"]["scopes"]["ScanEncoders"]
    assert 0 < scope["s_per_call"] < kernels["minibatch_grad_kernels"]["traced_s_per_call"]
    # read offline (its HLO text kept beside it), the kept trace gives the same table
    kept = kernel_times.main([str(path) + ".trace.json.gz", "--repeats", "1", "--top", "3"])
    grad = kernels["minibatch_grad_kernels"]
    assert [(op["hlo_op"], op["s_per_call"]) for op in kept["ops"]] == [(op["hlo_op"], op["s_per_call"]) for op in grad["ops"]]
    assert kept["traced_s_per_call"] == pytest.approx(grad["traced_s_per_call"])
    assert 0 < out["shares"]["scan_encoders_of_grad_ops"] < 1 and 0 < scope["share"] < 1
    assert "top ops of one minibatch gradient by host time (1 traced call)" in proc.stdout
    assert out["update"]["minibatches"] == 4 and out["iteration"]["samples_per_iteration"] == 4 * 2
    # a minibatch (8 samples / 2) of N = 2 teams is 8 scans; one forward pass of the tiny convs
    # ([24, 12, 4] outputs x 9 MACs, [12, 6, 8] x 36) bounds the gradient's flops from below
    assert out["update"]["minibatch_grad_flops"] > 2 * 8 * (24 * 12 * 4 * 9 + 12 * 6 * 8 * 36)
    assert out["shares"]["minibatch_grads_of_update_pieces"] > 0.1
    assert "physics_of_env_step" not in out["shares"] and "rollout_pieces_over_rollout" not in out["apart"]
    assert 0 < out["apart"]["scan_encoders_alone_over_grad_time"] < math.inf
    # every timed second passed within the subprocess (timed here)
    it = out["iteration"]
    assert it["first_iteration_s"] + it["iteration_s"] + upd["minibatch_grad_s"] < wall_s


def test_update_only_needs_a_readable_policy(tmp_path, capsys):
    with pytest.raises(SystemExit):
        profile_iteration.main(["--update-only", "--policy", str(tmp_path)])
    assert "is not a policy folder" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        profile_iteration.main(["--update-only"])
    assert "--update-only and --policy go together" in capsys.readouterr().err


def test_update_only_shapes_a_set_policys_batch_for_another_team_size(capsys):
    """A set policy's update is timed at any N (its per-robot views and actions scale with N, the
    payload's stays); the paper's network only at its own N, said in one line."""
    from algos.policy_file import load_policy

    env_info = load_policy("policies/set_mixed").meta["env"]  # trained on 2, 4, 6; N = 2 by default
    shapes, action_dim = profile_iteration.team_shapes(env_info, 6)
    assert shapes == {"height_scan": (6, 24, 12), "payload": (6,), "robot_anchor": (6, 3), "robots": (6, 58)}
    assert action_dim == 6 * 16
    assert profile_iteration.team_shapes(env_info, 2) == ({k: tuple(v) for k, v in env_info["obs_shapes"].items()}, 32)
    with pytest.raises(SystemExit):
        profile_iteration.main(["--update-only", "--policy", "policies/n2_flat", "--robots", "4"])
    assert "--robots 4: policies/n2_flat is the paper's network for N = 2" in capsys.readouterr().err


def test_a_bad_team_size_or_split_is_one_line_before_building(capsys):
    with pytest.raises(SystemExit):
        profile_iteration.main(["--robots", "9", "--worlds", "2", "--device", "cpu"])
    assert "num_robots must be an integer in 2..6, got 9" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        profile_iteration.main(["--robots", "2", "--worlds", "2", "--device", "cpu", "--ppo-set", "num_minibatches=5"])
    assert "must split into 5 minibatches" in capsys.readouterr().err


def test_the_scan_cnns_share_of_the_gradient_is_their_forward_and_backward_pass():
    """N = 4, the paper's CNN (24 x 12 scans, 16 then 32 channels, a 64-wide latent) in float32
    im2col convolutions with the critic's own CNN: the count is two networks' encoders, each a
    forward pass plus the weight and input gradients that the parameters need (no gradient into
    the scans themselves). The default banded convolutions count more (they multiply zeros)."""
    import jax.numpy as jnp

    from algos.ppo_config import resolve_ppo_config as ppo_config

    from algos.networks import SAVED_BEFORE_FAST_DEFAULTS

    config = ppo_config(64, "per_robot", SAVED_BEFORE_FAST_DEFAULTS)  # two float32 im2col CNNs
    B, N = 64, 4
    out = profile_iteration.scan_encoders_cost(config, jnp.ones((B, N, 24, 12)), jax.jit)
    conv1, conv2, dense = 24 * 12 * 16 * 9, 12 * 6 * 32 * 16 * 9, 12 * 6 * 32 * 64  # multiply-adds
    forward = 2 * (conv1 + conv2 + dense)
    backward = 2 * (conv1 + 2 * conv2 + 2 * dense)  # weight gradients, and input gradients above conv1
    expected = 2 * B * N * (forward + backward)
    assert out["scan_encoders_sets"] == 2
    assert out["scan_encoders_grad_flops"] == pytest.approx(expected, rel=0.15)
    assert out["scan_encoders_grad_bytes"] > 2 * B * N * 4 * (24 * 12 * 16 + 12 * 6 * 32 * 9)  # the activations
    banded = profile_iteration.scan_encoders_cost(ppo_config(64, "per_robot", {**SAVED_BEFORE_FAST_DEFAULTS, "conv_impl": "banded"}),
                                                  jnp.ones((B, N, 24, 12)), jax.jit)
    assert banded["scan_encoders_sets"] == 2 and banded["scan_encoders_grad_flops"] > out["scan_encoders_grad_flops"]
    set_config = ppo_config(64, "per_robot", {"policy_arch": "set"})
    assert profile_iteration.scan_encoders_cost(set_config, jnp.ones((B, N, 24, 12)), jax.jit) == {}
