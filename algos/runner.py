"""Host training loop (rsl_rl ``OnPolicyRunner`` style, JAX-jitted inside).

Each iteration is exactly one jitted ``rollout`` call and one jitted ``update`` call; the host
only times them, logs, and checkpoints. Outputs in ``out_dir``:

- ``config.json``: resolved ``PPOConfig`` + env sizes + seed,
- ``checkpoints/ckpt_<it>.msgpack``: train state, last obs, and (if the env supports it) the
  env state, every ``checkpoint_every`` iterations and at the end,
- ``metrics.csv`` and ``tb/`` via ``newtoncarry.logging.RunLogger``.

Exact resume needs the env's state outside JAX: if the env has ``save_state(env_state) ->
pytree of numpy`` and ``restore_state(pytree) -> env_state`` they are used; the restored pytree
has the same structure as ``save_state`` returned for a freshly reset env. Without them the
env is reset on resume (training continues, but not bit-identically).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import time
import warnings
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from algos import checkpoint as ckpt
from algos import ppo
from algos.ppo_config import PPOConfig, make_networks_from_config
from algos.policy_file import Policy, init_from
from algos.rollout_group import MixedSizeGroup, RolloutGroup
from newtoncarry.sim.device_memory import peak_memory_gb
from newtoncarry.logging import RunLogger, progress_bar
from newtoncarry.mdp.metrics import walking_metrics


def env_info(env) -> dict:
    """Sizes of ``env``; a mixed-size env (``envs``: ``{N: env}``) also gives its ``team_sizes``
    and ``envs_per_size``, and its smallest team's ``num_robots`` and ``action_dim``."""
    sizes = _team_envs(env)
    if sizes is None:
        return {"num_envs": env.num_envs, "num_robots": env.num_robots, "action_dim": env.action_dim}
    first = next(iter(sizes.values()))
    return {"num_envs": sum(e.num_envs for e in sizes.values()), "num_robots": first.num_robots,
            "action_dim": first.action_dim, "team_sizes": list(sizes),
            "envs_per_size": [e.num_envs for e in sizes.values()]}


def _team_envs(env) -> Optional[dict]:
    """``{N: env}`` of a mixed-size env (``newtoncarry.env.MixedTeamEnv``), else ``None``."""
    envs = getattr(env, "envs", None)
    return envs if isinstance(envs, dict) else None


def _scalars(tree: dict) -> dict:
    return {k: float(v) for k, v in jax.device_get(tree).items()}


def config_diff(saved: dict, current: dict) -> dict:
    """``{key: (saved, current)}`` for the keys of ``current`` whose value differs from a
    JSON-saved ``saved``."""
    current = json.loads(json.dumps(current))  # tuples -> lists, as saved
    return {k: (saved.get(k), v) for k, v in current.items() if saved.get(k) != v}


def _carry_tree(envs, env_states, obs) -> dict:
    """What a checkpoint stores of the environments: one entry per device (unwrapped for one)."""
    tree = {"obs": obs if len(envs) > 1 else obs[0]}
    if all(hasattr(e, "save_state") for e in envs):
        saved = [e.save_state(s) for e, s in zip(envs, env_states)]
        tree["env_state"] = saved if len(envs) > 1 else saved[0]
    return tree


def _restore_obs(fresh: dict, saved: dict) -> dict:
    """The checkpoint's observations; an observation the checkpoint predates (a view added to
    the env since) keeps its value from the fresh reset."""
    kept = {k: fresh[k] for k in fresh if k in saved}
    return {**fresh, **serialization.from_state_dict(kept, {k: saved[k] for k in kept})}


def _restore(path: str, envs, ts, env_states, obs):
    """Rebuild (train_state, env_states, obs, metadata) from a checkpoint, using freshly
    initialized objects as structure templates."""
    raw, meta = ckpt.restore_checkpoint(path)
    to_jax = lambda tree: jax.tree.map(jnp.asarray, tree)  # noqa: E731
    one = len(envs) == 1
    ts = to_jax(serialization.from_state_dict(ts, raw["train_state"]))
    saved_obs = [raw["obs"]] if one else [raw["obs"][str(g)] for g in range(len(envs))]
    obs = [to_jax(_restore_obs(fresh, saved)) for fresh, saved in zip(obs, saved_obs)]
    template = _carry_tree(envs, env_states, obs).get("env_state")
    if "env_state" in raw and template is not None:
        saved = serialization.from_state_dict(template, raw["env_state"])
        env_states = [e.restore_state(s) for e, s in zip(envs, [saved] if one else saved)]
    else:
        warnings.warn("checkpoint has no env state (or env cannot restore): env was reset")
    return ts, env_states, obs, meta


def train(
    env,
    config: PPOConfig,
    out_dir: str | os.PathLike,
    iterations: int,
    seed: int = 0,
    resume: bool = False,
    checkpoint_every: int = 50,
    log_every: int = 1,
    progress: bool = True,
    mesh: Optional[jax.sharding.Mesh] = None,
    keep_checkpoints: Optional[int] = None,
    compiler_options: Optional[dict] = None,
    time_budget_s: Optional[float] = None,
    init_policy: Optional[Policy] = None,
    init_actor_only: bool = False,
    on_save: Optional[Callable[[ppo.TrainState], None]] = None,
    report_every: Optional[int] = None,
    stop_when: Optional[Callable[[dict], bool]] = None,
) -> tuple[ppo.TrainState, list[dict]]:
    """Run ``iterations`` PPO iterations (on top of the checkpoint when resuming).

    Args:
        env: protocol env (``num_envs``, ``num_robots``, ``action_dim``, ``reset``, ``step``),
            or a list of G such envs, one per device of ``mesh`` (each with its own simulator;
            ``config.num_envs`` is then their total), see ``algos.rollout_group``; or a
            ``MixedTeamEnv`` (``envs``: ``{N: env}``) for mixed-size training of a set or
            decentralized policy on one device: one rollout per N, one update over all of them
            (``ppo.make_update``), metrics pooled and per size under ``n<N>/``.
        config: ``PPOConfig``; ``config.num_envs`` must equal ``env.num_envs``.
        out_dir: run directory.
        iterations: number of iterations to run in this call (rsl_rl ``learn`` semantics);
            0 only writes a checkpoint of the initial state.
        seed: PRNG seed for parameters, env reset and sampling (ignored state-wise on resume,
            where everything comes from the checkpoint).
        resume: continue from ``latest_checkpoint(out_dir/checkpoints)`` if there is one.
        checkpoint_every: save every M iterations (and always at the end).
        log_every: write a logger row every k iterations (history keeps every iteration).
        progress: show a tqdm bar.
        mesh: optional 1-D ``Mesh``; the update then runs data-parallel over its devices
            (with one env its rollout stays on the first device; with G envs each device
            rolls out its own).
        keep_checkpoints: keep only the newest k checkpoint files.
        compiler_options: XLA options for every ``jax.jit`` here (e.g. the tests use
            ``{"xla_backend_optimization_level": 0}`` to cut CPU compile time).
        time_budget_s: stop after the iteration that passes this many seconds of training
            (checkpointing as at the end), so that a job with a hard wall-clock limit ends
            cleanly and the next one resumes; ``None`` runs all ``iterations``.
        init_policy: start a fresh run from this policy's parameters and normalizer (fresh
            optimizer and episodes); ignored when resuming from a checkpoint.
        init_actor_only: take only ``init_policy``'s actor and normalizer; the critic starts fresh.
        on_save: called with the train state whenever a checkpoint is written (the training
            CLI exports its compact policy file there).
        report_every: print one plain progress line every k iterations (for logs that are
            read later, where the progress bar's redraws are noise).
        stop_when: called with every iteration's metrics; ``True`` ends the run after that
            iteration, checkpointed as at the end (a recipe stage's stop condition).
    Returns:
        final train state and the list of per-iteration metric dicts (``"iteration"`` = step).
        The first iteration's timings include compilation.
    """
    sizes = _team_envs(env)
    envs = list(sizes.values()) if sizes is not None else list(env) if isinstance(env, (list, tuple)) else [env]
    total_envs = sum(e.num_envs for e in envs)
    if config.num_envs != total_envs:
        raise ValueError(f"config.num_envs={config.num_envs} != env.num_envs={total_envs}")
    out_dir = os.fspath(out_dir)
    ckpt_dir = os.path.join(out_dir, "checkpoints")
    os.makedirs(out_dir, exist_ok=True)

    jit = lambda f: jax.jit(f, compiler_options=compiler_options)  # noqa: E731
    networks = make_networks_from_config(config, envs[0].action_dim)
    group = (RolloutGroup(envs, config, networks, jit, mesh) if sizes is None
             else MixedSizeGroup(env, config, networks, jit))
    init_key, env_key = jax.random.split(jax.random.PRNGKey(seed))
    env_states, obs = group.reset(env_key)
    ts = jit(lambda k, o: ppo.init_train_state(k, config, networks, o))(init_key, obs[0])

    latest = ckpt.latest_checkpoint(ckpt_dir) if resume else None
    if init_policy is not None and latest is None:
        ts = init_from(ts, init_policy, config, actor_only=init_actor_only)
    if resume and latest is None:
        start_from = "the initial policy" if init_policy is not None else "fresh"
        warnings.warn(f"resume requested but no checkpoint in {ckpt_dir}: starting from {start_from}")
    if latest is not None:
        ts, env_states, obs, meta = _restore(latest, envs, ts, env_states, obs)
        diff = config_diff(meta.get("config", {}), config.to_dict())
        # The restored train state carries the rate the run had reached; the config's is only a
        # starting rate (an --init-from run saves its policy's), so a difference there is no news.
        diff.pop("learning_rate", None)
        if diff:
            warnings.warn(f"resuming with a config that differs from the checkpoint: {diff}")
    env_states, obs = group.place(env_states, obs)
    if mesh is not None:
        ts = ppo.replicate(ts, mesh)
    start = int(ts.iteration)

    run_info = {"config": config.to_dict(), "seed": seed,
                "env": dict(env_info(envs[0] if sizes is None else env), num_envs=total_envs,
                            num_devices=len(envs) if sizes is None else 1)}
    with open(os.path.join(out_dir, "config.json"), "w") as f:
        json.dump(run_info, f, indent=2, sort_keys=True)

    robots = list(sizes) if sizes is not None else envs[0].num_robots
    out_of_memory_in = lambda stage: one_line_out_of_memory(stage, config, robots)  # noqa: E731
    if mesh is None:
        update = jit(ppo.make_update(config, networks))
    else:
        update = ppo.shard_update(
            ppo.make_update(config, networks, mesh.axis_names[0]), mesh, compiler_options
        )

    last_saved = start if latest is not None else None

    def save(ts, env_states, obs):
        nonlocal last_saved
        # on the host, once per checkpoint: a reduction inside the update would add to every compile
        if not all(np.isfinite(x).all() for x in jax.tree.leaves(jax.device_get(ts.params))):
            check_finite(int(ts.iteration), {}, last_saved, params_finite=False)
        last_saved = int(ts.iteration)
        tree = {"train_state": ts, **_carry_tree(envs, env_states, obs)}
        meta = dict(run_info, iteration=int(ts.iteration), has_env_state="env_state" in tree)
        ckpt.save_checkpoint(ckpt_dir, int(ts.iteration), tree, meta, keep=keep_checkpoints)
        if on_save is not None:
            on_save(ts)

    samples_per_iter = config.num_steps * total_envs
    history: list[dict] = []
    logger = RunLogger(out_dir, resume_step=start if latest is not None else None)
    bar = progress_bar(range(start, start + iterations), desc="ppo", unit="it", enabled=progress)
    t_start = time.perf_counter()
    try:
        for _ in bar:
            t0 = time.perf_counter()
            with out_of_memory_in("rollout"):
                ts, env_states, obs, batch, rollout_metrics = group.rollout(ts, env_states, obs)
                jax.block_until_ready(batch)
            t1 = time.perf_counter()
            with out_of_memory_in("PPO update"):
                ts, update_metrics = update(ts, batch)
                jax.block_until_ready(ts)
            t2 = time.perf_counter()

            it = int(ts.iteration)
            metrics = {**_scalars(rollout_metrics), **_scalars(update_metrics)}
            for prefix in group.metric_prefixes:  # pooled, and each team size's in a mixed run
                own = {k[len(prefix):]: v for k, v in metrics.items() if k.startswith(prefix)}
                metrics.update({prefix + k: v for k, v in walking_metrics(own).items()})
            metrics.update(
                {
                    "perf/rollout_time_s": t1 - t0,
                    "perf/update_time_s": t2 - t1,
                    "perf/samples_per_s": samples_per_iter / (t2 - t0),
                    "perf/total_samples": float(it * samples_per_iter),
                }
            )
            memory_gb = peak_memory_gb()  # GPU only: what a run of this size needs on a card
            if memory_gb is not None:
                metrics["perf/peak_memory_gb"] = memory_gb
            history.append({"iteration": it, **metrics})
            if (it - start) % log_every == 0:
                logger.log(metrics, step=it)
            check_finite(it, metrics, last_saved)
            bar.set_postfix(
                reward=f"{metrics['rollout/reward_mean']:.3f}",
                kl=f"{metrics['train/kl']:.4f}",
                lr=f"{metrics['train/learning_rate']:.1e}",
                refresh=False,  # shown at the bar's next redraw, so a log gets no line per iteration
            )
            if report_every and it % report_every == 0:
                bar.write(report_line(it, metrics))  # its own line, not glued to the bar's
            if it % checkpoint_every == 0:
                save(ts, env_states, obs)
            if stop_when is not None and stop_when(metrics):
                bar.write(f"stop condition met after iteration {it}")
                break
            if time_budget_s is not None and time.perf_counter() - t_start > time_budget_s:
                print(f"time budget of {time_budget_s:.0f} s reached after iteration {it}", flush=True)
                break
        if not history or history[-1]["iteration"] % checkpoint_every != 0:
            save(ts, env_states, obs)
    finally:
        logger.close()
        bar.close()
    return ts, history


class TrainingDiverged(RuntimeError):
    """The update produced non-finite parameters or losses; the run stopped without saving them."""


class OutOfDeviceMemory(RuntimeError):
    """JAX ran out of device memory in the rollout or the update; the message is one line that
    says where, at what size, and what to try (``out_of_memory_line``)."""


def out_of_memory_line(exc: BaseException, stage: str, worlds: int, robots, gradient_chunks: int = 1,
                       worlds_flag: str = "--envs") -> Optional[str]:
    """One line for an XLA ``RESOURCE_EXHAUSTED`` error in ``stage`` ("rollout", "PPO update"), None
    for any other error. ``robots``: N, or the team sizes of a mixed run. Only the update's
    activations shrink with ``gradient_chunks`` and bf16 matmuls, so the rollout's line offers
    fewer worlds alone. It starts with XLA's "Out of memory", which log readers look for
    (``eval.studies.recipe_ab.failure_line``), and fits the sweep table's 200 characters."""
    message = str(exc)
    if "RESOURCE_EXHAUSTED" not in message:
        return None
    size = re.search(r"allocate (\d[\d.]*\s*[KMGT]?i?B)", message)
    teams = ",".join(map(str, robots)) if isinstance(robots, (list, tuple)) else robots
    levers = "" if stage == "rollout" else (f"--ppo-set gradient_chunks={2 * gradient_chunks} (same update, less "
                                             "memory), network.matmul_dtype=bfloat16, or ")
    return (f"Out of memory in the {stage} at W={worlds}, N={teams}"
            f"{f' (allocating {size.group(1)})' if size else ''}: try {levers}fewer worlds ({worlds_flag})")


@contextlib.contextmanager
def one_line_out_of_memory(stage: str, config: PPOConfig, robots):
    """Re-raise XLA's out-of-memory error inside the block as ``OutOfDeviceMemory`` (one line)."""
    try:
        yield
    except jax.errors.JaxRuntimeError as e:
        line = out_of_memory_line(e, stage, config.num_envs, robots, config.gradient_chunks)
        if line is None:
            raise
        raise OutOfDeviceMemory(line) from e


def check_finite(iteration: int, metrics: dict, last_saved: Optional[int], params_finite: bool = True) -> None:
    """``TrainingDiverged`` when this iteration's update gave a non-finite loss (``metrics``) or
    left non-finite parameters (``params_finite``, checked before every checkpoint)."""
    bad = sorted(k for k in ("train/loss", "train/policy_loss", "train/value_loss")
                 if not math.isfinite(metrics.get(k, 0.0)))
    if not params_finite or bad:
        what = "non-finite parameters" if not params_finite else "a non-finite " + ", ".join(bad)
        kept = f"checkpoint of iteration {last_saved} kept" if last_saved is not None else "no checkpoint was written"
        raise TrainingDiverged(f"iteration {iteration}: the update gave {what}; training stopped ({kept}). "
                               "A smaller --ppo-set learning_rate / lr_max or max_grad_norm usually helps.")


def report_line(iteration: int, metrics: dict) -> str:
    """One line of the walking metrics and throughput for a log file ("-" for a value with no
    data yet, such as the walking metrics before any episode ended)."""
    def get(key: str, spec: str, scale: float = 1.0) -> str:
        value = metrics.get(key, float("nan")) * scale
        return format(value, spec) if math.isfinite(value) else "-"

    return (f"it {iteration}: xy rmse {get('walk/xy_vel_rmse', '.3f')} m/s (motionless "
            f"{get('walk/xy_vel_rmse_motionless', '.3f')}), yaw rmse {get('walk/yaw_rate_rmse', '.3f')} rad/s "
            f"({get('walk/yaw_rate_rmse_motionless', '.3f')}), distance ratio {get('walk/distance_ratio', '.2f')}, "
            f"swing {get('walk/swing_height_m', '.1f', 100.0)} cm, "
            f"episode {get('episode/length_s@done', '.1f')} s, reward {get('rollout/reward_mean', '.4f')}, "
            f"entropy {get('train/entropy', '.2f')}, lr {get('train/learning_rate', '.1e')}, "
            f"{get('perf/samples_per_s', '.0f')} samples/s")


def load_policy(
    checkpoint_path: str,
    example_obs: dict,
    deterministic: bool = True,
    compiler_options: Optional[dict] = None,
):
    """Rebuild a policy from a checkpoint for evaluation.

    ``example_obs``: an observation batch with the run's shapes (e.g. from ``env.reset``).
    Returns ``(act, train_state, metadata)`` where ``act(obs, key=None) -> action`` is jitted
    (deterministic = Gaussian mean).
    """
    raw, meta = ckpt.restore_checkpoint(checkpoint_path)
    config = PPOConfig.from_dict(meta["config"])
    networks = make_networks_from_config(config, meta["env"]["action_dim"])
    template = jax.eval_shape(
        lambda o: ppo.init_train_state(jax.random.PRNGKey(0), config, networks, o), example_obs
    )
    ts = jax.tree.map(jnp.asarray, serialization.from_state_dict(template, raw["train_state"]))
    # Parameters are arguments, not closure constants, so they are not baked into the program.
    policy = jax.jit(ppo.make_policy(config, networks, deterministic), compiler_options=compiler_options)

    def act(obs, key=None):
        return policy(ts.params, ts.normalizer, obs, key)

    return act, ts, meta
