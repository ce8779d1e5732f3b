"""Host training loop (rsl_rl ``OnPolicyRunner`` style, JAX-jitted inside).

Each iteration is exactly one jitted ``rollout`` call and one jitted ``update`` call
(``run_iteration``, which ``eval.perf.profile_iteration`` times as it is); the host only times
them, logs (``algos.train_logger``), checks (``algos.guards``) and checkpoints. Outputs in
``out_dir``:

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
import functools
import json
import os
import time
import warnings
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
from flax import serialization

from algos import checkpoint as ckpt
from algos import ppo, sharding
from algos.distributed import agree, barrier, gather_trees, is_lead, peer_errors
from algos.guards import check_finite, check_finite_params, one_line_out_of_memory
from algos.ppo_config import PPOConfig, make_networks_from_config
from algos.policy_file import Policy, init_from
from algos.rollout_group import MixedSizeGroup, RolloutGroup
from algos.train_logger import TrainLogger

#: The device->host reads of one iteration (``run_iteration``), in its order; its two
#: ``jax.block_until_ready`` calls wait for the device but copy nothing.
HOST_READS = {
    "rollout_metrics": "jax.device_get of the rollout's metrics",
    "iteration_counter": "int(ts.iteration)",
    "update_metrics": "jax.device_get of the update's metrics",
}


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


def _local_carries(envs, env_states, obs) -> dict:
    """This process's carries: ``{"obs": [per device], "env_state": [per device]}`` (the env state
    when the envs can save it)."""
    tree = {"obs": list(obs)}
    if all(hasattr(e, "save_state") for e in envs):
        tree["env_state"] = [e.save_state(s) for e, s in zip(envs, env_states)]
    return tree


def _carry_tree(envs, env_states, obs) -> dict:
    """What a checkpoint stores of the environments: one entry per device of the run, those of
    every process in device order (a collective when there are several); unwrapped for one."""
    tree = _local_carries(envs, env_states, obs)
    if jax.process_count() > 1:
        parts = gather_trees(tree)
        tree = {k: [x for part in parts for x in part[k]] for k in tree}
    return {k: v if len(v) > 1 else v[0] for k, v in tree.items()}


def _restore_obs(fresh: dict, saved: dict) -> dict:
    """The checkpoint's observations; an observation the checkpoint predates (a view added to
    the env since) keeps its value from the fresh reset."""
    kept = {k: fresh[k] for k in fresh if k in saved}
    return {**fresh, **serialization.from_state_dict(kept, {k: saved[k] for k in kept})}


def _restore(path: str, envs, ts, env_states, obs, first: int = 0, total: Optional[int] = None):
    """Rebuild (train_state, env_states, obs, metadata) from a checkpoint, using freshly
    initialized objects as structure templates; ``envs`` are the run's devices ``first`` ..
    of ``total`` (this process's, in a distributed run)."""
    raw, meta = ckpt.restore_checkpoint(path)
    to_jax = lambda tree: jax.tree.map(jnp.asarray, tree)  # noqa: E731
    total = len(envs) if total is None else total
    mine = lambda entries: [entries] if total == 1 else [entries[str(first + g)] for g in range(len(envs))]  # noqa: E731
    ts = to_jax(serialization.from_state_dict(ts, raw["train_state"]))
    obs = [to_jax(_restore_obs(fresh, saved)) for fresh, saved in zip(obs, mine(raw["obs"]))]
    template = _local_carries(envs, env_states, obs).get("env_state")
    if "env_state" in raw and template is not None:
        env_states = [e.restore_state(serialization.from_state_dict(t, s))
                      for e, t, s in zip(envs, template, mine(raw["env_state"]))]
    else:
        warnings.warn("checkpoint has no env state (or env cannot restore): env was reset")
    return ts, env_states, obs, meta


def _env_list(env) -> list:
    """The envs that roll out: a mixed-size env's sizes, the per-device list, or ``[env]``."""
    sizes = _team_envs(env)
    return list(sizes.values()) if sizes is not None else list(env) if isinstance(env, (list, tuple)) else [env]


def iteration_parts(env, config: PPOConfig, networks, jit: Callable = jax.jit, mesh: Optional[jax.sharding.Mesh] = None,
                    compiler_options: Optional[dict] = None) -> tuple[RolloutGroup, Callable]:
    """``(group, update)`` of ``train`` for ``env`` (one env, a list of one per mesh device, or a
    mixed-size env): its rollout group and its jitted update, data-parallel over ``mesh`` when given
    (``compiler_options`` go to that sharded update; ``jit`` compiles everything else)."""
    sizes = _team_envs(env)
    group = (RolloutGroup(_env_list(env), config, networks, jit, mesh) if sizes is None
             else MixedSizeGroup(env, config, networks, jit))
    if mesh is None:
        return group, jit(ppo.make_update(config, networks))
    return group, sharding.shard_update(ppo.make_update(config, networks, mesh.axis_names[0]), mesh, compiler_options)


def initial_state(group: RolloutGroup, config: PPOConfig, networks, jit: Callable = jax.jit, seed: int = 0):
    """``(train_state, env_states, obs)`` of a fresh run from ``seed``: the envs reset, the
    parameters initialized on the first device's observations."""
    init_key, env_key = jax.random.split(jax.random.PRNGKey(seed))
    env_states, obs = group.reset(env_key)
    ts = jit(lambda k, o: ppo.init_train_state(k, config, networks, o))(init_key, obs[0])
    return ts, env_states, obs


class Iteration(NamedTuple):
    """What ``run_iteration`` gives: the carries for the next iteration, the rollout's batch, the
    completed update count, both halves' scalars, and seconds (``rollout_s``, ``update_s`` and
    ``<read>_s`` for each of ``HOST_READS``)."""

    ts: ppo.TrainState
    env_states: list
    obs: list
    batch: object
    iteration: int
    rollout_metrics: dict
    update_metrics: dict
    times: dict


def _no_guard(stage: str):
    return contextlib.nullcontext()


def run_iteration(group: RolloutGroup, update: Callable, ts: ppo.TrainState, env_states, obs,
                  guard: Callable[[str], contextlib.AbstractContextManager] = _no_guard) -> Iteration:
    """One training iteration: ``group.rollout``, then ``update`` on its batch, each waited for,
    then the host reads of ``HOST_READS``, each timed on its own. ``guard(stage)`` wraps the
    rollout ("rollout") and the update ("PPO update"): ``train``'s one-line out-of-memory errors."""
    t0 = time.perf_counter()
    with guard("rollout"):
        ts, env_states, obs, batch, rollout_metrics = group.rollout(ts, env_states, obs)
        jax.block_until_ready(batch)
    t1 = time.perf_counter()
    with guard("PPO update"):
        ts, update_metrics = update(ts, batch)
        jax.block_until_ready(ts)
    t2 = time.perf_counter()
    rollout_metrics = _scalars(rollout_metrics)
    t3 = time.perf_counter()
    iteration = int(ts.iteration)
    t4 = time.perf_counter()
    update_metrics = _scalars(update_metrics)
    t5 = time.perf_counter()
    times = {"rollout_s": t1 - t0, "update_s": t2 - t1, "rollout_metrics_s": t3 - t2, "iteration_counter_s": t4 - t3,
             "update_metrics_s": t5 - t4}
    return Iteration(ts, env_states, obs, batch, iteration, rollout_metrics, update_metrics, times)


class _Checkpoints:
    """``train``'s checkpoint writer: the train state with the envs' carries and the run's info,
    after the parameters are checked finite; ``last_saved`` is the newest iteration written."""

    def __init__(self, directory: str, envs: list, run_info: dict, keep: Optional[int],
                 on_save: Optional[Callable[[ppo.TrainState], None]], last_saved: Optional[int]):
        self.directory, self.envs, self.run_info, self.keep, self.on_save = directory, envs, run_info, keep, on_save
        self.last_saved = last_saved

    def save(self, ts: ppo.TrainState, env_states, obs) -> None:
        check_finite_params(int(ts.iteration), ts.params, self.last_saved)
        self.last_saved = int(ts.iteration)
        tree = {"train_state": ts, **_carry_tree(self.envs, env_states, obs)}  # every process's carries
        if not is_lead():  # process 0 writes the run's files
            return
        meta = dict(self.run_info, iteration=int(ts.iteration), has_env_state="env_state" in tree)
        ckpt.save_checkpoint(self.directory, int(ts.iteration), tree, meta, keep=self.keep)
        if self.on_save is not None:
            self.on_save(ts)


def _check_layout(meta: dict, devices: int) -> None:
    """``ValueError`` when a checkpoint comes from a run over other devices or processes: its
    carries are per device, so ``--resume`` needs the same layout."""
    saved = meta.get("env", {})
    theirs = (int(saved.get("num_devices", 1)), int(saved.get("num_processes", 1)))
    ours = (devices, jax.process_count())
    if theirs != ours:
        raise ValueError(f"--resume: the checkpoint is of a run over {theirs[0]} device(s) in {theirs[1]} "
                         f"process(es), this one has {ours[0]} in {ours[1]}: resume with the same layout")


def _starting_point(ckpt_dir: str, resume: bool, group: RolloutGroup, config: PPOConfig, ts, env_states, obs,
                    init_policy: Optional[Policy], init_actor_only: bool):
    """``(ts, env_states, obs, resumed)``: the run's latest checkpoint when resuming from one, else
    the fresh state, from ``init_policy``'s parameters when given."""
    latest = ckpt.latest_checkpoint(ckpt_dir) if resume else None
    if latest is None:
        if init_policy is not None:
            ts = init_from(ts, init_policy, config, actor_only=init_actor_only)
        if resume:
            start_from = "the initial policy" if init_policy is not None else "fresh"
            warnings.warn(f"resume requested but no checkpoint in {ckpt_dir}: starting from {start_from}")
        return ts, env_states, obs, False
    _check_layout(ckpt.restore_checkpoint(latest)[1], 1 if isinstance(group, MixedSizeGroup) else group.global_devices)
    ts, env_states, obs, meta = _restore(latest, group.envs, ts, env_states, obs, group.first_index,
                                         group.global_devices)
    diff = config_diff(meta.get("config", {}), config.to_dict())
    # The restored train state carries the rate the run had reached; the config's is only a
    # starting rate (an --init-from run saves its policy's), so a difference there is no news.
    diff.pop("learning_rate", None)
    if diff:
        warnings.warn(f"resuming with a config that differs from the checkpoint: {diff}")
    return ts, env_states, obs, True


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
            or a list of G such envs, one per device of ``mesh`` (``config.num_envs`` is then
            their total, see ``algos.rollout_group``); or a ``MixedTeamEnv`` (``envs``: ``{N: env}``)
            for mixed-size training of a set or decentralized policy on one device (metrics
            pooled and per size under ``n<N>/``).
        config: ``PPOConfig``; ``config.num_envs`` must equal ``env.num_envs``.
        out_dir: run directory.
        iterations: iterations to run in this call (rsl_rl ``learn`` semantics); 0 only writes
            a checkpoint of the initial state.
        seed: PRNG seed for parameters, env reset and sampling (unused on resume).
        resume: continue from ``latest_checkpoint(out_dir/checkpoints)`` if there is one.
        checkpoint_every: save every M iterations (and always at the end).
        log_every: write a logger row every k iterations (history keeps every iteration).
        progress: show a tqdm bar.
        mesh: optional 1-D ``Mesh``; the update then runs data-parallel over its devices
            (with one env its rollout stays on the first device; with G envs each device
            rolls out its own).
        keep_checkpoints: keep only the newest k checkpoint files.
        compiler_options: XLA options for every ``jax.jit`` here (the tests cut CPU compile time).
        time_budget_s: stop after the iteration that passes this many seconds since this call
            began (set-up and compilation included; checkpointed as at the end), so that a job
            with a wall-clock limit ends cleanly and the next one resumes; ``None`` runs all
            ``iterations``.
        init_policy: start a fresh run from this policy's parameters and normalizer (fresh
            optimizer and episodes); ignored when resuming from a checkpoint.
        init_actor_only: take only ``init_policy``'s actor and normalizer; the critic starts fresh.
        on_save: called with the train state whenever a checkpoint is written (the training
            CLI exports its compact policy file there).
        report_every: print one plain progress line every k iterations (for logs read later).
        stop_when: called with every iteration's metrics; ``True`` ends the run after that
            iteration, checkpointed as at the end (a recipe stage's stop condition).
    Returns:
        final train state and the list of per-iteration metric dicts (``"iteration"`` = step).
        The first iteration's timings include compilation. Raises ``guards.TrainingDiverged``
        and ``guards.OutOfDeviceMemory`` with one-line messages.
    """
    t_start = time.perf_counter()  # the budget counts the set-up below too (initial state, checkpoint)
    sizes, envs = _team_envs(env), _env_list(env)
    total_envs = sum(e.num_envs for e in envs) * jax.process_count()  # every process holds as many
    if config.num_envs != total_envs:
        raise ValueError(f"config.num_envs={config.num_envs} != env.num_envs={total_envs}")
    out_dir = os.fspath(out_dir)
    ckpt_dir = os.path.join(out_dir, "checkpoints")
    os.makedirs(out_dir, exist_ok=True)

    jit = lambda f: jax.jit(f, compiler_options=compiler_options)  # noqa: E731
    networks = make_networks_from_config(config, envs[0].action_dim)
    group, update = iteration_parts(env, config, networks, jit, mesh, compiler_options)
    ts, env_states, obs = initial_state(group, config, networks, jit, seed)
    ts, env_states, obs, resumed = _starting_point(ckpt_dir, resume, group, config, ts, env_states, obs,
                                                   init_policy, init_actor_only)
    env_states, obs = group.place(env_states, obs)
    if mesh is not None:
        ts = sharding.replicate(ts, mesh)
    start = int(ts.iteration)

    run_info = {"config": config.to_dict(), "seed": seed,
                "env": dict(env_info(envs[0] if sizes is None else env), num_envs=total_envs,
                            num_devices=group.global_devices if sizes is None else 1,
                            num_processes=jax.process_count())}
    if is_lead():
        ckpt.atomic_write(os.path.join(out_dir, "config.json"), json.dumps(run_info, indent=2, sort_keys=True).encode())
    guard = functools.partial(one_line_out_of_memory, config=config,
                              robots=list(sizes) if sizes is not None else envs[0].num_robots)
    checkpoints = _Checkpoints(ckpt_dir, envs, run_info, keep_checkpoints, on_save, start if resumed else None)
    log = TrainLogger(out_dir, start, iterations, resumed, config.num_steps * total_envs, group.metric_prefixes,
                      log_every, report_every, progress, enabled=is_lead())
    with peer_errors(), contextlib.closing(log):  # a collective with a dead peer ends in the watchdog's line
        for _ in log.iterations():
            step = run_iteration(group, update, ts, env_states, obs, guard)
            ts, env_states, obs, it = step.ts, step.env_states, step.obs, step.iteration
            metrics = log.record(it, step.rollout_metrics, step.update_metrics, step.times)
            del step  # its batch: not held through the next iteration
            check_finite(it, metrics, checkpoints.last_saved)
            log.show(it, metrics)
            if it % checkpoint_every == 0:
                checkpoints.save(ts, env_states, obs)
            # every process stops together, on process 0's decisions (its clock, the pooled metrics)
            if agree(stop_when is not None and stop_when(metrics)):
                log.write(f"stop condition met after iteration {it}")
                break
            if agree(time_budget_s is not None and time.perf_counter() - t_start > time_budget_s):
                if is_lead():
                    print(f"time budget of {time_budget_s:.0f} s reached after iteration {it}", flush=True)
                break
        if not log.history or log.history[-1]["iteration"] % checkpoint_every != 0:
            checkpoints.save(ts, env_states, obs)
        barrier("checkpoint written")  # the other processes read process 0's files after this
    return ts, log.history
