"""``PPOConfig.gradient_chunks``: the same update in K sequential chunks of each minibatch (less
peak memory), for the paper's network and a mixed-size set batch; the split it needs, checked
in one line; the compile-only memory report; and the one line a user gets when memory runs out."""

from __future__ import annotations

import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from algos import guards, ppo
from algos.policy_file import load_policy
from algos.rollout import make_rollout
from algos.ppo_config import PPOConfig, make_networks_from_config, resolve_ppo_config, validate_ppo_config
from algos.rollout_group import MixedSizeGroup
from tests.toy_env import FAST_COMPILE, TINY_PPO_SET, ToyCarryEnv, ToyMixedEnv, fast_jit, tiny_config

T, W = 8, 16  # 128 samples: minibatches of 64, chunks of 32 and 16
OOM = "RESOURCE_EXHAUSTED: Out of memory while trying to allocate 35.19GiB. [executable_name='jit_update']"


def rollout_batch(env, config, group=None):
    """The train state after one rollout of ``env`` and that rollout's batch."""
    nets = make_networks_from_config(config, 32)
    if group is None:
        env_state, obs = fast_jit(env.reset)(jax.random.PRNGKey(0))
        ts = fast_jit(lambda k, o: ppo.init_train_state(k, config, nets, o))(jax.random.PRNGKey(1), obs)
        ts, _, _, batch, _ = fast_jit(make_rollout(env, config, nets))(ts, env_state, obs)
    else:
        group = group(env, config, nets, fast_jit)
        env_states, obs = group.reset(jax.random.PRNGKey(0))
        ts = fast_jit(lambda k, o: ppo.init_train_state(k, config, nets, o))(jax.random.PRNGKey(1), obs[0])
        ts, _, _, batch, _ = group.rollout(ts, env_states, obs)
    return nets, ts, batch


def assert_same_update(config, nets, ts, batch, chunks):
    """One update with 1 and with ``chunks`` gradient chunks from the same state and batch: the
    same parameters, optimizer state and metrics (every one, per size included)."""
    want_ts, want = fast_jit(ppo.make_update(config, nets))(ts, batch)
    chunked = dataclasses.replace(config, gradient_chunks=chunks)
    got_ts, got = fast_jit(ppo.make_update(chunked, nets))(ts, batch)
    leaves = lambda s: jax.tree_util.tree_leaves_with_path((s.params, s.opt_state))  # noqa: E731
    # Attention logits are blind to a bias shared by every key (the softmax drops it), so its
    # gradient is 0 up to float noise, which Adam scales up to a step: no exact update to compare.
    compared = [(jax.tree_util.keystr(p), a, b) for (p, a), (_, b) in zip(leaves(got_ts), leaves(want_ts))
                if "['key']['bias']" not in jax.tree_util.keystr(p)]
    diff = max(float(np.max(np.abs(a - b))) for path, a, b in compared if path.startswith("[0]"))
    print(f"K = {chunks}: max |param difference| {diff:.2e}")
    for path, a, b in compared:
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6, err_msg=path)
    assert set(got) == set(want)
    for k in want:
        np.testing.assert_allclose(got[k], want[k], rtol=1e-4, atol=1e-6, err_msg=k)
    # the update moved the parameters (so agreeing meant something)
    assert not all(np.allclose(a, b) for a, b in zip(jax.tree.leaves(ts.params), jax.tree.leaves(want_ts.params)))
    return want


@pytest.fixture(scope="module")
def paper_network():
    config = tiny_config(num_envs=W, num_steps=T)  # per_robot, 2 epochs x 2 minibatches of 64
    return config, *rollout_batch(ToyCarryEnv(num_envs=W, num_robots=2, episode_length=5, arena=0.6), config)


@pytest.mark.parametrize("chunks", [2, 4])
def test_chunked_gradients_give_the_same_update_for_the_paper_network(paper_network, chunks):
    metrics = assert_same_update(*paper_network, chunks)
    assert metrics["train/grad_norm"] > 0 and metrics["train/clip_frac"] >= 0


def test_chunked_gradients_give_the_same_update_over_several_team_sizes():
    # 2 sizes x 4 worlds x 4 steps: minibatches of 8 samples a size, both sizes chunked alike
    config = tiny_config(num_envs=8, num_steps=4, update_epochs=1, policy_arch="set", set_layers=1)
    nets, ts, batch = rollout_batch(ToyMixedEnv(sizes=(2, 3), num_envs=4, episode_length=3), config, MixedSizeGroup)
    metrics = assert_same_update(config, nets, ts, batch, 4)
    assert {"n2/train/kl", "n3/train/value_loss"} <= set(metrics)  # per-size aux compared too


DATA_PARALLEL_SCRIPT = """
import dataclasses, json, jax, numpy as np
from algos import ppo
from algos.sharding import make_mesh, shard_update
from tests.toy_env import FAST_COMPILE, ToyCarryEnv, fast_jit, tiny_config
from tests.test_gradient_chunks import rollout_batch
config = tiny_config(num_envs=8, num_steps=4)  # minibatches of 16 samples, 8 a device, 4 a chunk
nets, ts, batch = rollout_batch(ToyCarryEnv(num_envs=8, num_robots=2, episode_length=5, arena=0.6), config)
one, _ = fast_jit(ppo.make_update(config, nets))(ts, batch)
chunked = dataclasses.replace(config, gradient_chunks=2)
two, _ = shard_update(ppo.make_update(chunked, nets, "data"), make_mesh(), FAST_COMPILE)(ts, batch)
diff = lambda a, b: max(float(np.max(np.abs(x - y))) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
print("RESULT" + json.dumps({"devices": jax.device_count(), "err": diff(one.params, two.params),
                             "moved": diff(one.params, ts.params)}))
"""


def test_chunks_split_each_devices_share_in_the_data_parallel_update():
    from tests.host_devices import run_on_two_host_devices

    out = run_on_two_host_devices(DATA_PARALLEL_SCRIPT)
    assert out["devices"] == 2 and out["moved"] > 1e-4 and out["err"] < 1e-6, out


def test_a_minibatch_that_does_not_split_into_the_chunks_is_one_line():
    config = tiny_config(num_envs=W, num_steps=T, gradient_chunks=3)
    with pytest.raises(ValueError, match=r"^T\*W = 8\*16 \(team size 2\): a minibatch of 64 samples per device "
                                         r"does not split into gradient_chunks=3 equal chunks$"):
        validate_ppo_config(config, {2: W})
    with pytest.raises(ValueError, match="gradient_chunks must be >= 1, got 0"):
        validate_ppo_config(dataclasses.replace(config, gradient_chunks=0))
    # over 2 devices each holds 32 samples of a minibatch: 4 chunks split it, 64 do not
    validate_ppo_config(dataclasses.replace(config, gradient_chunks=4), {2: W}, num_devices=2)
    with pytest.raises(ValueError, match="a minibatch of 32 samples per device"):
        validate_ppo_config(dataclasses.replace(config, gradient_chunks=64), {2: W}, num_devices=2)


def test_the_training_cli_sets_and_checks_gradient_chunks(tmp_path):
    import scenarios.train as train

    assert resolve_ppo_config(8, "per_robot", {"gradient_chunks": "2"}).gradient_chunks == 2
    # a plain run of W = 8 (--iterations makes it one: with no run flag the quickstart recipe runs):
    # T*W = 24*8 in the default 4 minibatches of 48 samples
    with pytest.raises(SystemExit, match=r"^scenarios.train: .*48 samples .* gradient_chunks=5 equal chunks$"):
        train.main(["--envs", "8", "--iterations", "1", "--ppo-set", "gradient_chunks=5", "--out", str(tmp_path / "run")])
    # a policy file written before the field loads with it off
    saved = PPOConfig().to_dict()
    del saved["gradient_chunks"]
    assert PPOConfig.from_dict(saved) == PPOConfig()


def test_the_memory_report_compiles_the_update_and_chunks_shrink_its_temp(tmp_path):
    import eval.perf.profile_iteration as profile_iteration

    def report(chunks):
        path = tmp_path / f"memory_{chunks}.json"
        argv = ["--memory-only", "--policy", "policies/n2_flat", "--worlds", "2", "--json", str(path),
                "--ppo-set", f"gradient_chunks={chunks}"]
        t0 = time.perf_counter()
        profile_iteration.main(argv + [a for s in TINY_PPO_SET for a in ("--ppo-set", s)],
                               compiler_options=FAST_COMPILE)
        return json.loads(path.read_text()), time.perf_counter() - t0

    (one, one_s), (two, _) = report(1), report(2)
    memory = one["update_memory"]
    assert one["memory_only"] and one["worlds"] == 2 and one["jax_device"] == "cpu" and "XLA:CPU" in one["note"]
    assert "update" not in one and "iteration" not in one  # nothing was run
    assert memory["temp_bytes"] > 0 and memory["argument_bytes"] > 0 and memory["output_bytes"] > 0
    # the program holds its arguments, outputs and temporaries at once; only outputs written into
    # donated arguments are counted once, and the compile happened within the call (timed here)
    parts = ("argument_bytes", "output_bytes", "temp_bytes", "generated_code_bytes")
    assert 0 <= memory["alias_bytes"] <= min(memory["argument_bytes"], memory["output_bytes"])
    assert max(memory[k] for k in parts) <= memory["total_bytes"] <= sum(memory[k] for k in parts)
    assert 0 < memory["compile_s"] < one_s
    # the update's outputs hold the new train state: its parameters and Adam's two moments of them
    env_info = load_policy("policies/n2_flat").meta["env"]
    nets = make_networks_from_config(PPOConfig.from_dict(one["ppo"]), env_info["action_dim"])
    obs = {k: jax.ShapeDtypeStruct((1, *env_info["obs_shapes"][k]), jnp.float32) for k in nets.obs_keys}
    params = jax.eval_shape(nets.init, jax.random.PRNGKey(0), obs)
    assert memory["output_bytes"] >= 3 * sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(params))
    assert two["ppo"]["gradient_chunks"] == 2
    assert two["update_memory"]["temp_bytes"] < memory["temp_bytes"]
    assert two["update_memory"]["argument_bytes"] == memory["argument_bytes"]  # the same batch


def test_out_of_memory_is_one_line_with_what_to_try():
    oom = jax.errors.JaxRuntimeError(OOM)
    assert guards.out_of_memory_line(oom, "PPO update", 8192, 4) == (
        "Out of memory in the PPO update at W=8192, N=4 (allocating 35.19GiB): try --ppo-set gradient_chunks=2 "
        "(same update, less memory), network.matmul_dtype=bfloat16, or fewer worlds (--envs)")
    # already chunked: the next step; a mixed run names its sizes; the rollout has one lever
    assert "gradient_chunks=4" in guards.out_of_memory_line(oom, "PPO update", 8192, 4, gradient_chunks=2)
    assert guards.out_of_memory_line(oom, "rollout", 4096, [2, 4]) == (
        "Out of memory in the rollout at W=4096, N=2,4 (allocating 35.19GiB): try fewer worlds (--envs)")
    assert guards.out_of_memory_line(RuntimeError("INVALID_ARGUMENT: bad shape"), "PPO update", 8, 2) is None
    assert "\n" not in guards.out_of_memory_line(RuntimeError(OOM + "\nBuffer assignment:\n..."), "PPO update", 8, 2)


def test_the_bench_and_the_sweep_record_the_same_line(tmp_path):
    import types

    import eval.perf.bench as bench

    import eval.perf.sweep as sweep

    args = types.SimpleNamespace(robots=4, worlds=8192, ppo_overrides=["gradient_chunks=2"])
    line = bench.section_error("ppo", jax.errors.JaxRuntimeError(OOM), args)
    assert line.startswith("Out of memory in the PPO iteration at W=8192, N=4") and "gradient_chunks=4" in line
    assert line.endswith("fewer worlds (--worlds)")
    assert bench.section_error("env", jax.errors.JaxRuntimeError(OOM), args) == f"JaxRuntimeError: {OOM}"
    # the sweep's table carries the bench's line whole (its cell keeps 200 characters)
    with open(tmp_path / "bench_n4_w8192.json", "w") as f:
        json.dump({"robots": 4, "worlds": 8192, "device": "gpu", "ppo": {"error": line}, "memory": {}}, f)
    md, _ = sweep.write_table(str(tmp_path), points=[(4, 8192)])
    assert f"| 4 | 8192 | failed: {line} |" in open(md).read()


def test_the_training_cli_says_out_of_memory_in_one_line(tmp_path, monkeypatch):
    """An update that runs out of memory (a fake one, on the toy team) ends the CLI with the line,
    no traceback."""
    import newtoncarry.env
    import newtoncarry.mdp.observations as observations
    import scenarios.train as train

    class ToyEnv(ToyCarryEnv):
        observation_shapes = observations.observation_shapes(2)

    def update_out_of_memory(config, networks, axis_name=None):
        def update(ts, batch):
            raise jax.errors.JaxRuntimeError(OOM)
        return update

    monkeypatch.setattr(newtoncarry.env, "TeamCarryEnv", lambda cfg: ToyEnv(num_envs=8, num_robots=2))
    monkeypatch.setattr(ppo, "make_update", update_out_of_memory)
    with pytest.raises(SystemExit) as e:
        train.main(["--envs", "8", "--iterations", "1", "--out", str(tmp_path / "run"),
                    *[a for s in TINY_PPO_SET for a in ("--ppo-set", s)]])
    assert str(e.value.code) == ("scenarios.train: Out of memory in the PPO update at W=8, N=2 (allocating 35.19GiB): "
                                 "try --ppo-set gradient_chunks=2 (same update, less memory), "
                                 "network.matmul_dtype=bfloat16, or fewer worlds (--envs)")


def test_the_update_profile_times_the_chunked_gradient_and_counts_the_whole_minibatch(tmp_path):
    """``eval.perf.profile_iteration --update-only`` times the gradient the update takes (in its chunks)
    but counts the whole minibatch's work: XLA counts a loop body once, so a chunked program's
    count alone would read as 1/K of it."""
    import eval.perf.profile_iteration as profile_iteration

    counts = {}
    for k in (1, 2):
        path = tmp_path / f"k{k}.json"
        argv = ["--update-only", "--policy", "policies/n2_flat", "--worlds", "2", "--repeats", "1", "--json", str(path),
                "--ppo-set", f"gradient_chunks={k}", *[a for s in TINY_PPO_SET for a in ("--ppo-set", s)]]
        profile_iteration.main(argv, compiler_options=FAST_COMPILE)
        out = json.loads(path.read_text())
        assert out["ppo"]["gradient_chunks"] == k and out["update"]["minibatch_grad_s"] > 0
        counts[k] = out["update"]["minibatch_grad_flops"], out["update"]["minibatch_grad_bytes"]
    assert counts[2] == counts[1] and counts[1][0] > 0
