"""Where one PPO iteration's time goes: the rollout and the update split into their pieces,
the runner's device->host reads, and the compilations of steady-state iterations.

    python -m eval.perf.profile_iteration --robots 4 --worlds 2048 --device cuda:0 --repeats 10 \
        --json docs/results/profile_gpu_n4_w2048.json [--ppo-set matmul_dtype=bfloat16 ...]

The environment is the real ``TeamCarryEnv`` (``newtoncarry.scenario.scenario``), the PPO config
the training CLI's (Table IV defaults, ``--ppo-set`` overrides). Every timing is the median of
``--repeats`` calls of a jitted function, each ended by ``jax.block_until_ready``, after one
call that compiles and warms it up. A piece is timed for one iteration's worth of its work
(T = ``num_steps`` env steps, E x M = ``update_epochs`` x ``num_minibatches`` minibatches):

``iteration``  the runner's own iteration (``algos.runner.run_iteration``, which ``runner.train``
               loops over): ``rollout.make_rollout``, ``ppo.make_update`` and the host reads
               (``runner.HOST_READS``); one iteration compiles, ``repeats`` more are timed while
               ``jax.monitoring`` counts backend compilations and traces (both must stay 0);
``rollout``    ``physics``: ``env.fns.step`` alone in a T-step ``lax.scan`` (``eval.perf.bench``'s
               ``env_bare`` without the policy); ``env_step``: the full ``env.step``
               (observations, rewards, resets) with the same fixed actions; ``policy_forward``:
               actor + critic on a [W] batch, T times; ``action_sampling``: Gaussian draw and
               log-prob, T times;
``update``     ``gae``; ``minibatch_grad``: the loss's ``value_and_grad`` on one minibatch as the
               update takes it (``ppo.make_minibatch_grad``, in its ``gradient_chunks``; an
               update runs E x M), with XLA's cost analysis of its compiled program
               (``minibatch_grad_flops``, ``minibatch_grad_bytes``: what the compiler counts on
               this device, so the rate a gradient reaches can be set against the device's peak),
               and the part of that count in the height-scan CNNs (``scan_encoders_grad_*``;
               ``scan_encoders_grad_s``: their gradient timed alone, which ``apart`` sets against the
               whole gradient timed alone);
               ``optimizer_step``: clip + Adam, one of E x M steps run in a scan;
               ``normalizer_update``;
``shares``     parts of wholes, each within [0, 1]: a piece timed apart over its pieces' sum (a
               program of its own is no part of the fused whole), ``update_of_rollout_and_update``
               and ``host_reads_of_iteration`` over the ``iteration`` medians; ``apart``: each sum of
               pieces timed apart over its fused whole (``shares``' docstring).

``--update-only --policy DIR`` times the update alone, with no simulator (it runs where Warp is
absent): the rollout is ``SyntheticObsEnv``'s random observations shaped like DIR's policy, so
only the ``update`` pieces and its memory mean anything; the PPO config is the policy's, then
``--ppo-set``. A set or decentralized policy is timed at any ``--robots N`` (default: its own).

``--kernels K`` also traces ``repeats`` calls of the minibatch gradient and of the scan CNNs'
gradient with the JAX profiler and writes each one's top K ops by device time
(``update.minibatch_grad_kernels``, ``update.scan_encoders_grad_kernels``: ``eval.perf.kernel_times``;
on a GPU its kernels, on the CPU its HLO ops), each with its HLO instruction and the JAX op it came
from: where the gradient's time goes, which its cost analysis does not say. The part of the traced
gradient's op time in the scan encoders' ops (by their JAX op names) is
``shares.scan_encoders_of_grad_ops``.

``--memory-only --policy DIR`` runs nothing: it lowers and compiles that update from abstract
inputs (no batch is allocated, so any W compiles on a small machine) and writes XLA's
``memory_analysis`` of the program (``update_memory``: argument, output, temp and generated-code
bytes); on the CPU that is XLA:CPU's buffer assignment, which differs from the GPU's.

The fixed actions are N(0, std) draws at the policy's initial std, so the physics meets the
load an untrained policy gives it (a standing team takes far fewer solver iterations, see
``eval.perf.bench``); ``physics`` and ``env_step`` start every call from the simulator state the
timed iterations left (``env.save_state`` / ``restore_state``), so they do the same work.
Writes the command, device, versions and every number (``eval.perf.bench``'s conventions) and
prints a table.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import sys
import time
from typing import Callable

import numpy as np

from eval.perf.kernel_times import kernel_table, kernel_times

#: ``jax.monitoring`` duration events of an XLA compilation and of a jaxpr trace.
BACKEND_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
TRACE_EVENT = "/jax/core/compile/jaxpr_trace_duration"

#: The scan encoders' module, as the JAX op names of a gradient's HLO name it
#: (``.../Actor.features/Trunk_0/ScanEncoders_0/...``): the part of the traced gradient in them.
SCAN_SCOPES = ("ScanEncoders",)

class SyntheticObsEnv:
    """Random observations, rewards and episode ends of a policy's shapes (the env protocol of
    ``rollout.make_rollout``): a batch for timing the update where no simulator runs. About one
    world in 100 ends its episode each step, a fifth of them by the time limit."""

    def __init__(self, num_envs: int, obs_shapes: dict, action_dim: int):
        self.num_envs, self.action_dim = num_envs, action_dim
        self.obs_shapes = {k: tuple(v) for k, v in obs_shapes.items()}

    def _obs(self, key):
        import jax

        keys = jax.random.split(key, len(self.obs_shapes))
        return {k: jax.random.normal(kk, (self.num_envs, *s)) for kk, (k, s) in zip(keys, self.obs_shapes.items())}

    def reset(self, key):
        return key, self._obs(key)

    def step(self, key, action):
        import jax

        key, obs_key, reward_key, end_key = jax.random.split(key, 4)
        obs, end = self._obs(obs_key), jax.random.uniform(end_key, (self.num_envs,))
        reward = jax.random.normal(reward_key, (self.num_envs,))
        return key, obs, reward, end < 0.008, (end >= 0.008) & (end < 0.01), {"final_obs": obs}


def team_shapes(env_info: dict, robots: int) -> tuple[dict, int]:
    """A policy file's observation shapes and action width for a team of ``robots``: its
    per-robot views (``[N, ...]``) and actions scale with N, the team-wide ones stay."""
    n = int(env_info["num_robots"])
    shapes = {k: (robots, *s[1:]) if len(s) >= 2 and s[0] == n else tuple(s) for k, s in env_info["obs_shapes"].items()}
    return shapes, int(env_info["action_dim"]) // n * robots


def median_seconds(fn: Callable, *args, repeats: int, before: Callable | None = None) -> float:
    """Median seconds of ``fn(*args)`` to its results being ready, after one warm-up call;
    ``before()`` runs untimed ahead of every call."""
    import jax

    before = before or (lambda: None)
    before()
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        before()
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


@contextlib.contextmanager
def count_compilations():
    """``{"backend_compiles", "jaxpr_traces"}`` counted while inside the block."""
    import jax

    counts = {"backend_compiles": 0, "jaxpr_traces": 0}

    def listener(event, duration_secs, **_):
        if event == BACKEND_COMPILE_EVENT:
            counts["backend_compiles"] += 1
        elif event == TRACE_EVENT:
            counts["jaxpr_traces"] += 1

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield counts
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


def profile_iterations(env, config, networks, repeats: int, jit: Callable) -> tuple[dict, dict]:
    """Runner iterations (``algos.runner.run_iteration``, as ``runner.train`` runs them): one that
    compiles, then ``repeats`` timed ones. Returns the medians and what the pieces are timed on:
    the last rollout's batch and the train state it was updated from (its parameters, optimizer
    and normalizer; only its key differs, which the pieces do not read)."""
    from algos import runner

    group, update = runner.iteration_parts(env, config, networks, jit)
    ts, env_states, obs = runner.initial_state(group, config, networks, jit, seed=0)
    t0 = time.perf_counter()
    step = runner.run_iteration(group, update, ts, env_states, obs)
    warmup_s = time.perf_counter() - t0
    runs = []
    with count_compilations() as compilations:
        for _ in range(repeats):
            ts_before_update = step.ts
            step = runner.run_iteration(group, update, step.ts, step.env_states, step.obs)
            runs.append(step.times)
    med = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
    host_s = sum(med[f"{name}_s"] for name in runner.HOST_READS)
    samples = config.num_steps * env.num_envs
    out = {
        "iteration": {"rollout_s": med["rollout_s"], "update_s": med["update_s"], "host_reads_s": host_s,
                      "iteration_s": med["rollout_s"] + med["update_s"] + host_s, "first_iteration_s": warmup_s,
                      "samples_per_iteration": samples,
                      # as the runner reports it: samples over rollout + update
                      "samples_per_s": samples / (med["rollout_s"] + med["update_s"])},
        "host_syncs": {"transfers_per_iteration": len(runner.HOST_READS),
                       "arrays_per_iteration": len(step.rollout_metrics) + 1 + len(step.update_metrics),
                       "seconds_per_iteration": host_s,
                       **{f"{name}_s": med[f"{name}_s"] for name in runner.HOST_READS}},
        "recompilations": {"steady_state_iterations": repeats, **compilations},
    }
    return out, {"ts": ts_before_update, "env_state": step.env_states[0], "batch": step.batch}


def profile_rollout(env, config, networks, state: dict, repeats: int, jit: Callable) -> dict:
    """The rollout's pieces, each for T env steps (the whole is timed by ``profile_iterations``)."""
    import jax
    import jax.numpy as jnp
    import warp as wp
    from jax import lax

    from algos import ppo, rollout

    T, W = config.num_steps, env.num_envs
    ts, batch = state["ts"], state["batch"]
    # numpy draws: eager jax.random would compile a program for them
    noise = np.random.default_rng(1).normal(size=(T, W, env.action_dim))
    actions = jnp.asarray(math.exp(config.network.init_log_std) * noise, jnp.float32)
    push = jnp.zeros((W, 3), jnp.float32)
    saved = env.save_state(state["env_state"])

    def restore():
        env.restore_state(saved)
        wp.synchronize_device(env.sim.device)  # the restore's copies and kernels are done

    def physics(actions):
        def body(checksum, action):
            ro = env.fns.step(env.joint_targets(env.clip_actions(action)).astype(jnp.float32), push)
            return checksum + jnp.sum(ro["joint_q"]), None  # a consumed read-out keeps the call

        return lax.scan(body, jnp.zeros(()), actions)[0]

    def env_steps(env_state, actions):
        def body(s, action):
            s, obs, reward, terminated, truncated, info = env.step(s, action)
            return s, (obs, reward, terminated, truncated, info)  # kept, as the rollout keeps them

        return lax.scan(body, env_state, actions)

    def policy_forward(params, normalizer, obs):
        def body(_, o):
            net_obs = ppo.network_inputs(config, networks, normalizer, o)
            return None, (networks.actor(params, net_obs)[0], networks.critic(params, net_obs))

        return lax.scan(body, None, obs)[1]

    def action_sampling(key, mean, log_std):
        def body(key, x):
            key, sample_key = jax.random.split(key)
            return key, rollout.sample_action(sample_key, *x)

        return lax.scan(body, key, (mean, log_std))[1]

    return {
        "steps": T,
        "physics_s": median_seconds(jit(physics), actions, repeats=repeats, before=restore),
        "env_step_s": median_seconds(jit(env_steps), state["env_state"], actions, repeats=repeats, before=restore),
        "policy_forward_s": median_seconds(jit(policy_forward), ts.params, ts.normalizer, batch.obs,
                                           repeats=repeats),
        "action_sampling_s": median_seconds(jit(action_sampling), jax.random.PRNGKey(2), batch.action_mean,
                                            batch.action_log_std, repeats=repeats),
    }


def cost_analysis(compiled) -> dict:
    """XLA's cost analysis (``flops``, ``bytes accessed``) of a compiled program."""
    cost = compiled.cost_analysis()
    return cost[0] if isinstance(cost, list) else cost  # older jax: one dict per device program


def scan_encoders_cost(config, scans, jit: Callable, repeats: int = 0, kernels: int = 0) -> dict:
    """XLA's count (flops, bytes) of the height-scan CNNs' share of a minibatch gradient: the
    forward and backward pass of the paper network's scan encoders on ``scans`` (one set each in
    the actor and the critic, so twice one set's, unless the critic reads the actor's latents:
    ``scan_encoders_sets``), against a random cotangent so that nothing folds away. With
    ``repeats``, also ``scan_encoders_grad_s``: the median seconds of that compiled program times
    the same sets, the CNNs' part of the gradient timed alone (XLA fuses and schedules them
    otherwise inside the whole gradient, so this is an estimate of what they take there); with
    ``kernels``, ``scan_encoders_grad_kernels``: ``eval.perf.kernel_times`` of one set's program, its
    top ``kernels`` ops. Empty for the set architectures, whose encoder is not this module."""
    import jax

    from algos.networks import ScanEncoders

    net = config.network
    if net.policy_arch != "per_robot":
        return {}
    encoders = ScanEncoders(net.encoder_mode, tuple(net.conv_channels), net.latent_dim, net.conv_impl,
                            net.matmul_dtype, net.cnn_dtype)
    params = encoders.init(jax.random.PRNGKey(0), scans[:1])
    latents = jax.eval_shape(encoders.apply, params, scans)
    cotangent = jax.random.normal(jax.random.PRNGKey(1), latents.shape, latents.dtype)

    def params_grad(params, scans, cotangent):
        return jax.vjp(lambda p: encoders.apply(p, scans), params)[1](cotangent)

    args = (params, scans, cotangent)
    grad = jit(params_grad).lower(*args).compile()
    cost = cost_analysis(grad)
    sets = 2 if net.critic_scan == "own" else 1  # the critic's own, or the actor's latents only
    out = {"scan_encoders_sets": sets, "scan_encoders_grad_flops": sets * cost["flops"],
           "scan_encoders_grad_bytes": sets * cost["bytes accessed"]}
    if repeats:
        out["scan_encoders_grad_s"] = sets * median_seconds(grad, *args, repeats=repeats)
    if kernels:
        out["scan_encoders_grad_kernels"] = kernel_times(grad, *args, repeats=max(repeats, 1), top=kernels)
    return out


def profile_update(config, networks, state: dict, repeats: int, jit: Callable, kernels: int = 0,
                   keep_trace: str | None = None) -> dict:
    """The update's pieces: GAE, one minibatch gradient, one optimizer step, the normalizer (the
    whole is timed by ``profile_iterations``); with ``kernels``, the top ``kernels`` ops of the
    minibatch gradient and of the scan CNNs' gradient by device time (``eval.perf.kernel_times``;
    ``keep_trace``: where to copy the minibatch gradient's trace)."""
    import jax
    import optax
    from jax import lax

    from algos import losses, ppo
    from algos.normalizer import update_normalizer

    ts, batch = state["ts"], state["batch"]
    steps = config.update_epochs * config.num_minibatches
    gae = jit(lambda b: ppo.gae_samples(config, b))

    def first_minibatch(samples):
        """The first T W / M samples and their advantages as the update feeds them."""
        size = samples.ret.size // config.num_minibatches
        mb = jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:])[:size], samples)
        return mb, losses.normalize_advantages(mb.advantage, None) if config.normalize_advantage else mb.advantage

    minibatch, advantage = jit(first_minibatch)(gae(batch))
    # the update's own minibatch gradient (its gradient_chunks too), compiled ahead once: the
    # same executable is timed and cost-analysed
    minibatch, advantage = {None: minibatch}, {None: advantage}
    args = (ts.params, ts.normalizer, minibatch, advantage)
    grad = jit(ppo.make_minibatch_grad(config, networks)).lower(*args).compile()
    # XLA's cost analysis counts a loop body once, so the counts come from the one-chunk program
    # (compiled, not run): the minibatch's work whatever gradient_chunks is
    whole = dataclasses.replace(config, gradient_chunks=1)
    cost = cost_analysis(grad if whole == config else jit(ppo.make_minibatch_grad(whole, networks)).lower(*args).compile())
    encoders = scan_encoders_cost(config, minibatch[None].obs["height_scan"], jit, repeats, kernels)
    _, grads = grad(ts.params, ts.normalizer, minibatch, advantage)
    tx = ppo.make_optimizer(config)

    def optimizer_steps(params, opt_state, grads):
        def body(carry, _):
            params, opt_state = carry
            updates, opt_state = tx.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), None

        return lax.scan(body, (params, opt_state), None, length=steps)[0]

    return {
        "minibatches": steps,
        "gae_s": median_seconds(gae, batch, repeats=repeats),
        "minibatch_grad_s": median_seconds(grad, *args, repeats=repeats),
        "minibatch_grad_flops": cost["flops"],
        "minibatch_grad_bytes": cost["bytes accessed"],
        **({"minibatch_grad_kernels": kernel_times(grad, *args, repeats=repeats, top=kernels, scopes=SCAN_SCOPES,
                                                    keep_trace=keep_trace)}
           if kernels else {}),
        **encoders,
        "optimizer_step_s": median_seconds(jit(optimizer_steps), ts.params, ts.opt_state, grads,
                                           repeats=repeats) / steps,
        "normalizer_update_s": median_seconds(jit(update_normalizer), ts.normalizer, batch.obs, repeats=repeats),
    }


MEMORY_FIELDS = ("argument", "output", "alias", "temp", "generated_code")


def update_memory(env, config, networks, jit: Callable) -> dict:
    """XLA's memory analysis of ``ppo.make_update``'s program for ``env``'s batch, compiled from
    ``jax.eval_shape`` stand-ins: nothing is allocated or run. ``total_bytes`` is argument + output
    + temp + generated code - alias (the outputs written into donated arguments)."""
    import jax
    import jax.numpy as jnp

    from algos import ppo
    from algos.rollout import make_rollout

    key = jax.ShapeDtypeStruct((2,), jnp.uint32)
    env_state, obs = jax.eval_shape(env.reset, key)
    ts = jax.eval_shape(lambda k, o: ppo.init_train_state(k, config, networks, o), key, obs)
    batch = jax.eval_shape(make_rollout(env, config, networks), ts, env_state, obs)[3]
    t0 = time.perf_counter()
    stats = jit(ppo.make_update(config, networks)).lower(ts, batch).compile().memory_analysis()
    out = {f"{name}_bytes": int(getattr(stats, f"{name}_size_in_bytes")) for name in MEMORY_FIELDS}
    out["total_bytes"] = sum(out[f"{n}_bytes"] for n in MEMORY_FIELDS if n != "alias") - out["alias_bytes"]
    return {**out, "compile_s": time.perf_counter() - t0}


UPDATE_PIECES = ("gae", "minibatch_grads", "optimizer_steps", "normalizer_update")
ROLLOUT_PIECES = ("env_step", "policy_forward", "action_sampling")


def shares(it: dict, roll: dict | None, upd: dict) -> tuple[dict, dict]:
    """``(shares, apart)``. A piece timed as a program of its own (own dispatch and wait, no fusion)
    is no part of the fused whole the runner times, so its share is of its pieces' sum, and
    ``apart`` sets each lone sum (and the CNNs' lone gradient) against its whole: above 1 where
    lone programs lose more than they save. ``--update-only``: the update's pieces only."""
    n = upd["minibatches"]
    update = {"gae": upd["gae_s"], "minibatch_grads": n * upd["minibatch_grad_s"],
              "optimizer_steps": n * upd["optimizer_step_s"], "normalizer_update": upd["normalizer_update_s"]}
    out = {"host_reads_of_iteration": it["host_reads_s"] / it["iteration_s"],
           **{f"{k}_of_update_pieces": v / sum(update.values()) for k, v in update.items()}}
    apart = {"update_pieces_over_update": sum(update.values()) / it["update_s"]}
    if roll is not None:
        rollout = {k: roll[f"{k}_s"] for k in ROLLOUT_PIECES}
        out |= {"update_of_rollout_and_update": it["update_s"] / (it["rollout_s"] + it["update_s"]),
                **{f"{k}_of_rollout_pieces": v / sum(rollout.values()) for k, v in rollout.items()},
                # both T-step scans of the same actions from the same state, the physics one step's part
                "physics_of_env_step": roll["physics_s"] / roll["env_step_s"]}
        apart["rollout_pieces_over_rollout"] = sum(rollout.values()) / it["rollout_s"]
    if "scan_encoders_grad_flops" in upd:  # XLA's count of the CNNs' work, part of its count of the gradient's
        out["scan_encoders_of_grad_flops"] = upd["scan_encoders_grad_flops"] / upd["minibatch_grad_flops"]
        apart["scan_encoders_alone_over_grad_bytes"] = upd["scan_encoders_grad_bytes"] / upd["minibatch_grad_bytes"]
    if "scan_encoders_grad_s" in upd:
        apart["scan_encoders_alone_over_grad_time"] = upd["scan_encoders_grad_s"] / upd["minibatch_grad_s"]
    if "minibatch_grad_kernels" in upd:  # the encoders' ops within the traced whole gradient
        out["scan_encoders_of_grad_ops"] = upd["minibatch_grad_kernels"]["scopes"][SCAN_SCOPES[0]]["share"]
    return out, apart


def table(out: dict) -> str:
    it, roll, upd, sh, apart = out["iteration"], out.get("rollout"), out["update"], out["shares"], out["apart"]
    n, hs = upd["minibatches"], out["host_syncs"]
    rows = [
        ("iteration (runner loop)", it["iteration_s"], ""),
        ("  rollout (make_rollout)", it["rollout_s"], f"{it['rollout_s'] / it['iteration_s']:.1%} of iteration"),
    ]
    T = None if roll is None else roll["steps"]
    rows += [] if roll is None else [
        (f"    physics (fns.step x {T})", roll["physics_s"], f"{sh['physics_of_env_step']:.1%} of env step"),
        *[(f"    {k.replace('_', ' ')} (x {T}{', physics in it' if k == 'env_step' else ''})", roll[f"{k}_s"],
           f"{sh[f'{k}_of_rollout_pieces']:.1%} of the pieces") for k in ROLLOUT_PIECES],
        ("    the pieces timed apart", sum(roll[f"{k}_s"] for k in ROLLOUT_PIECES),
         f"{apart['rollout_pieces_over_rollout']:.2f} x rollout"),
    ]
    encoders = [] if "scan_encoders_of_grad_flops" not in sh else [(
        "      of it: the height-scan CNNs", n * upd["scan_encoders_grad_s"] if "scan_encoders_grad_s" in upd else None,
        ("" if "scan_encoders_alone_over_grad_time" not in apart
         else f"alone {apart['scan_encoders_alone_over_grad_time']:.2f} x its time, ")
        + f"{apart['scan_encoders_alone_over_grad_bytes']:.2f} x its bytes, "
        f"{sh['scan_encoders_of_grad_flops']:.0%} of its flops (XLA's count)")]
    rows += [
        ("  update (make_update)", it["update_s"],
         "" if roll is None else f"{sh['update_of_rollout_and_update']:.1%} of rollout + update"),
        ("    GAE", upd["gae_s"], f"{sh['gae_of_update_pieces']:.1%} of the pieces"),
        (f"    minibatch grad (x {n})", n * upd["minibatch_grad_s"],
         f"{sh['minibatch_grads_of_update_pieces']:.1%} of the pieces, "
         f"{upd['minibatch_grad_flops'] / upd['minibatch_grad_s'] / 1e12:.2f} TFLOP/s"),
        *encoders,
        (f"    optimizer step (x {n})", n * upd["optimizer_step_s"],
         f"{sh['optimizer_steps_of_update_pieces']:.1%} of the pieces"),
        ("    normalizer update", upd["normalizer_update_s"], f"{sh['normalizer_update_of_update_pieces']:.1%} of the pieces"),
        ("    the pieces timed apart", it["update_s"] * apart["update_pieces_over_update"],
         f"{apart['update_pieces_over_update']:.2f} x update"),
        (f"  host reads ({hs['transfers_per_iteration']} transfers, {hs['arrays_per_iteration']} arrays)",
         it["host_reads_s"], f"{sh['host_reads_of_iteration']:.1%} of iteration"),
    ]
    lines = [f"{'piece':<40} {'ms':>10}  share"] + [
        f"{name:<40} {'' if s is None else f'{1e3 * s:.2f}':>10}  {share}" for name, s, share in rows]
    rc = out["recompilations"]
    speed = (f"update of {it['samples_per_iteration']} samples" if roll is None
             else f"{it['samples_per_s']:.0f} samples/s")
    lines.append(f"{speed}; {rc['backend_compiles']} compilations and "
                 f"{rc['jaxpr_traces']} traces in {rc['steady_state_iterations']} steady-state iterations")
    for key, what in (("minibatch_grad_kernels", "one minibatch gradient"),
                      ("scan_encoders_grad_kernels", "one set of the height-scan CNNs' gradient")):
        if key in upd:
            lines += kernel_table(upd[key], what)
    return "\n".join(lines)


def main(argv=None, compiler_options: dict | None = None) -> dict:
    """``compiler_options`` go to every ``jax.jit`` (the tests cut CPU compile time with them)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", type=int, default=None,
                   help="team size N (default 4; with --update-only the policy's, another N for a set or "
                   "decentralized policy)")
    p.add_argument("--worlds", type=int, default=2048)
    p.add_argument("--device", default=None, help="Warp device (cpu, cuda:0); default: Warp's default")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--ppo-set", action="append", default=[], metavar="PATH=VALUE", dest="ppo_overrides",
                   help="override a PPOConfig field as scenarios.train does (repeatable)")
    p.add_argument("--update-only", action="store_true",
                   help="time the update alone on random observations shaped like --policy's (no simulator)")
    p.add_argument("--memory-only", action="store_true",
                   help="compile --policy's update for --worlds from abstract inputs and write XLA's memory "
                   "analysis of it (nothing runs)")
    p.add_argument("--policy", default=None, help="with --update-only or --memory-only: the policy folder whose "
                   "shapes and PPO config to use (its parameters are not used)")
    p.add_argument("--kernels", type=int, default=0, metavar="K",
                   help="also trace the minibatch gradient and the scan CNNs' gradient with the JAX profiler "
                   "and write their top K ops by device time (update.minibatch_grad_kernels, "
                   "update.scan_encoders_grad_kernels; default 0: off)")
    p.add_argument("--keep-trace", default=None, metavar="FILE",
                   help="with --kernels: copy the minibatch gradient's perfetto trace (.json.gz) to FILE and its "
                   "HLO text to FILE.hlo.txt (python -m eval.perf.kernel_times FILE reads them again)")
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args(argv)
    if args.keep_trace and not args.kernels:
        p.error("--keep-trace needs --kernels")
    if args.kernels < 0:
        p.error(f"--kernels must be 0 (off) or more, got {args.kernels}")
    if args.memory_only and args.policy is None:
        p.error("--memory-only needs --policy")
    args.update_only = args.update_only or args.memory_only  # the same synthetic batch, compiled only
    if args.update_only != (args.policy is not None):
        p.error("--update-only and --policy go together")

    import jax

    from algos import runner
    from algos.ppo_config import make_networks_from_config, resolve_ppo_config, validate_ppo_config
    from eval.provenance import versions, write_json
    from newtoncarry.overrides import parse_overrides
    from newtoncarry.sim.device_memory import peak_memory

    def jit(f):
        return jax.jit(f, compiler_options=compiler_options)

    overrides = parse_overrides(args.ppo_overrides)
    command = " ".join(["python -m eval.perf.profile_iteration", *(sys.argv[1:] if argv is None else argv)])
    t0 = time.perf_counter()
    if args.update_only:
        from algos.policy_file import PolicyFileError, load_policy

        try:
            policy = load_policy(args.policy)
        except PolicyFileError as e:
            p.error(str(e))
        robots = policy.num_robots if args.robots is None else args.robots
        if robots != policy.num_robots and policy.config.network.policy_arch == "per_robot":
            p.error(f"--robots {robots}: {args.policy} is the paper's network for N = {policy.num_robots} "
                    "(another N needs a set or decentralized policy)")
        env = SyntheticObsEnv(args.worlds, *team_shapes(policy.meta["env"], robots))
        try:
            config = resolve_ppo_config(args.worlds, "per_robot", overrides, base=policy.config)
            validate_ppo_config(config, {robots: args.worlds})
        except ValueError as e:
            p.error(str(e))
        device, graph_mode = jax.devices()[0].device_kind, None
    else:
        from eval.provenance import device_name
        from newtoncarry.config import validate_env_config
        from newtoncarry.env import TeamCarryEnv
        from newtoncarry.scenario import scenario

        args.robots = 4 if args.robots is None else args.robots
        try:
            env_cfg = scenario(robots=args.robots, envs=args.worlds, device=args.device)
            validate_env_config(env_cfg)
            config = resolve_ppo_config(args.worlds, "per_robot", overrides)
            validate_ppo_config(config, {args.robots: args.worlds})
        except ValueError as e:
            p.error(str(e))
        env = TeamCarryEnv(env_cfg)
        robots, device, graph_mode = args.robots, device_name(args.device), env.fns.graph_mode.name
    build_s = time.perf_counter() - t0
    networks = make_networks_from_config(config, env.action_dim)
    out = {"command": command, "robots": robots, "worlds": args.worlds, "device": device,
           "jax_device": jax.devices()[0].device_kind, "versions": versions(), "graph_mode": graph_mode,
           "update_only": args.update_only, "repeats": args.repeats, "ppo": config.to_dict(), "build_s": build_s,
           "host_reads": runner.HOST_READS}
    if args.memory_only:
        out.update(memory_only=True, update_memory=update_memory(env, config, networks, jit))
        if jax.devices()[0].platform == "cpu":
            out["note"] = ("XLA:CPU's buffer assignment: a GPU's compiler fuses and schedules otherwise, so compare "
                           "these with each other, not with a GPU's peak")
        summary = json.dumps(out["update_memory"])
    else:
        iteration, state = profile_iterations(env, config, networks, args.repeats, jit)
        out.update(iteration)
        if not args.update_only:
            out["rollout"] = profile_rollout(env, config, networks, state, args.repeats, jit)
        out["update"] = profile_update(config, networks, state, args.repeats, jit, args.kernels,
                                       args.keep_trace)
        out["shares"], out["apart"] = shares(out["iteration"], out.get("rollout"), out["update"])
        out["memory"] = peak_memory()
        summary = table(out)
    print(summary, flush=True)
    if args.json:
        write_json(args.json, out)
        print(f"wrote {os.path.relpath(args.json)}")
    return out


if __name__ == "__main__":
    main()
