"""Compact policy files: what evaluation, replay and continued training need, nothing more.

A policy folder ``policies/<name>/`` holds

- ``policy.msgpack``: actor and critic parameters (float16 by default, restored as float32) and
  the observation normalizer's statistics (float32), in ``flax.serialization`` msgpack;
- ``policy.json``: the PPO config, the scenario arguments of the environment it was trained on
  (``newtoncarry.scenario.scenario``), the observation shapes and the training progress.

A full checkpoint (``algos.checkpoint``) also holds the optimizer and the environments' state
for an exact resume; this file drops both, so it is a few MB and can be committed.
"""

from __future__ import annotations

import dataclasses
import json
import os
import warnings
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from algos import ppo
from algos.ppo_config import PPOConfig, make_networks_from_config
from algos.checkpoint import atomic_write
from algos.networks import Networks
from newtoncarry.config import MAX_ROBOTS, MIN_ROBOTS

PARAMS_FILE = "policy.msgpack"
META_FILE = "policy.json"
FORMAT = 1


class PolicyFileError(ValueError):
    """A policy folder that cannot be used here (missing, corrupt, or for another setting)."""


@dataclasses.dataclass(frozen=True)
class Policy:
    """A loaded policy: networks, parameters, normalizer and what it was trained on."""

    config: PPOConfig
    networks: Networks
    params: Any
    normalizer: Any
    meta: dict
    directory: str

    @property
    def num_robots(self) -> int:
        return int(self.meta["env"]["num_robots"])

    @property
    def team_sizes(self) -> list[int]:
        """The team sizes it was trained on (several for a mixed-size run)."""
        return [int(n) for n in self.meta["env"].get("team_sizes", [self.num_robots])]

    @property
    def learning_rate(self) -> Optional[float]:
        """The adaptive learning rate its training ended with (None for files written before
        it was recorded)."""
        lr = self.meta.get("learning_rate")
        return float(lr) if lr is not None and lr > 0 else None

    @property
    def scenario(self) -> dict:
        """Keyword arguments of ``newtoncarry.scenario.scenario`` for its training environment."""
        return dict(self.meta.get("scenario", {}))

    def check_observations(self, obs: dict) -> None:
        """Raise one clear :class:`PolicyFileError` when ``obs`` (``[W, ...]``) does not fit. The
        robot count of a team-size-agnostic policy's per-robot inputs may be any N in 2..6."""
        want = self.meta["env"]["obs_shapes"]
        for key, shape in want.items():
            if key not in obs:
                raise PolicyFileError(f"{self.directory}: the policy reads observation {key!r}, the env gives none")
            got = list(np.shape(obs[key])[1:])
            any_team = key in self.networks.per_robot_keys and len(got) == len(shape)  # [N, ...]
            if any_team and got[1:] == list(shape[1:]) and MIN_ROBOTS <= got[0] <= MAX_ROBOTS:
                continue
            if got != list(shape):
                team, shape = ((f"{MIN_ROBOTS}..{MAX_ROBOTS}", ["N", *shape[1:]]) if any_team
                               else (self.num_robots, shape))
                raise PolicyFileError(
                    f"{self.directory}: policy for N = {team} robots expects {key} of shape "
                    f"{tuple(shape)}; this env gives {tuple(got)}")

    def actor(self, deterministic: bool = True) -> Callable:
        """Jitted ``act(obs, key=None) -> action [W, 16 N]`` (deterministic: the Gaussian mean)."""
        policy = jax.jit(ppo.make_policy(self.config, self.networks, deterministic))
        return lambda obs, key=None: policy(self.params, self.normalizer, obs, key)


def _obs_template(shapes: dict) -> dict:
    return {k: jnp.zeros((1, *shape), jnp.float32) for k, shape in shapes.items()}


def save_policy(directory: str, train_state: ppo.TrainState, config: PPOConfig, env_info: dict,
                obs_shapes: dict, scenario: Optional[dict] = None, progress: Optional[dict] = None,
                dtype: str = "float16") -> str:
    """Write ``directory/policy.msgpack`` and ``policy.json`` (atomically, each). ``env_info``
    has ``num_robots`` and ``action_dim`` (and ``team_sizes``, the sizes of a mixed-size run;
    default ``[num_robots]``); ``obs_shapes`` the per-world observation shapes (of
    ``num_robots``)."""
    os.makedirs(directory, exist_ok=True)
    host = jax.device_get({"params": train_state.params, "normalizer": train_state.normalizer})
    params = jax.tree.map(lambda x: np.asarray(x, dtype), host["params"])
    payload = serialization.to_state_dict({"params": params, "normalizer": host["normalizer"]})
    atomic_write(os.path.join(directory, PARAMS_FILE), serialization.msgpack_serialize(payload))
    meta = {
        "format": FORMAT,
        "ppo": config.to_dict(),
        "env": {"num_robots": int(env_info["num_robots"]), "action_dim": int(env_info["action_dim"]),
                "team_sizes": [int(n) for n in env_info.get("team_sizes", [env_info["num_robots"]])],
                "obs_shapes": {k: [int(d) for d in v] for k, v in obs_shapes.items()}},
        "scenario": scenario or {},
        "progress": progress or {},
        "param_dtype": dtype,
        # the adaptive rate it ended with: a run continuing from it starts there (scenarios.train)
        "learning_rate": float(jax.device_get(train_state.lr)),
    }
    atomic_write(os.path.join(directory, META_FILE), json.dumps(meta, indent=2, sort_keys=True).encode())
    return directory


def update_progress(directory: str, **fields) -> None:
    """Add ``fields`` to the training progress in ``directory/policy.json`` (atomically); the
    parameters are left as they are."""
    path = os.path.join(directory, META_FILE)
    with open(path) as f:
        meta = json.load(f)
    meta["progress"] = {**meta.get("progress", {}), **fields}
    atomic_write(path, json.dumps(meta, indent=2, sort_keys=True).encode())


def load_policy(directory: str) -> Policy:
    """Read a policy folder; any problem is one :class:`PolicyFileError` naming the file."""
    directory = os.fspath(directory)
    if not os.path.isdir(directory):
        raise PolicyFileError(f"no policy folder {directory!r}")
    for name in (META_FILE, PARAMS_FILE):
        if not os.path.isfile(os.path.join(directory, name)):
            raise PolicyFileError(f"{directory} is not a policy folder: {name} is missing")
    try:
        with open(os.path.join(directory, META_FILE)) as f:
            meta = json.load(f)
        config = PPOConfig.from_dict(meta["ppo"])
        env = meta["env"]
        action_dim, shapes = int(env["action_dim"]), env["obs_shapes"]
    except (ValueError, KeyError, TypeError) as e:
        raise PolicyFileError(f"{directory}/{META_FILE} is not a readable policy description ({e})") from None
    if meta.get("format") != FORMAT:
        raise PolicyFileError(f"{directory}: policy format {meta.get('format')!r}, this code reads {FORMAT}")
    networks = make_networks_from_config(config, action_dim)
    example = _obs_template(shapes)
    template = {
        "params": jax.eval_shape(lambda o: networks.init(jax.random.PRNGKey(0), o), example),
        "normalizer": ppo.init_obs_normalizer(config, networks, example),
    }
    try:
        with open(os.path.join(directory, PARAMS_FILE), "rb") as f:
            raw = serialization.msgpack_restore(f.read())
        restored = serialization.from_state_dict(template, raw)
        _check_shapes(template["params"], restored["params"])
    except Exception as e:  # msgpack, structure and shape errors all mean the same to a user
        raise PolicyFileError(f"{directory}/{PARAMS_FILE} does not hold this policy's parameters ({e})") from None
    params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), restored["params"])
    normalizer = jax.tree.map(jnp.asarray, restored["normalizer"])
    return Policy(config, networks, params, normalizer, meta, directory)


def _check_shapes(template, tree) -> None:
    for (path, want), got in zip(jax.tree_util.tree_flatten_with_path(template)[0], jax.tree.leaves(tree)):
        if tuple(np.shape(got)) != tuple(want.shape):
            raise ValueError(f"{jax.tree_util.keystr(path)} has shape {np.shape(got)}, expected {want.shape}")


def init_from(train_state: ppo.TrainState, policy: Policy, config: PPOConfig,
              actor_only: bool = False) -> ppo.TrainState:
    """``train_state`` with the policy's parameters and normalizer and a fresh optimizer (the
    train state's key and iteration count are kept). A run whose ``network.critic_scan`` gives the
    critic other parameters (``"own"`` against ``"actor"`` or ``"shared"``, which have the same)
    takes the policy's actor and keeps its own fresh critic (a warning says so); ``actor_only``
    keeps the fresh critic in any case (the control of an A/B whose other arm's critic must start
    fresh). Raises :class:`PolicyFileError` when the networks do not match."""
    params = policy.params
    own_cnn = lambda c: c.network.critic_scan == "own"  # noqa: E731
    other_critic = own_cnn(policy.config) != own_cnn(config)
    if actor_only or other_critic:
        params = {**policy.params, "critic": train_state.params["critic"]}
    if other_critic and not actor_only:
        warnings.warn(f"--init-from: the critic starts fresh (critic_scan {policy.config.network.critic_scan!r} "
                      f"-> {config.network.critic_scan!r}); the actor and normalizer are {policy.directory}'s. "
                      "A fresh critic can unlearn a trained actor's walking (docs/results/README.md): "
                      "to continue a trained policy, keep its critic_scan")
    try:
        _check_shapes(train_state.params, params)
        if jax.tree.structure(train_state.params) != jax.tree.structure(params):
            raise ValueError("the network layout differs")
        if jax.tree.structure(train_state.normalizer) != jax.tree.structure(policy.normalizer):
            raise ValueError("the normalized observations differ (ppo normalize_keys)")
        _check_shapes(train_state.normalizer, policy.normalizer)
    except ValueError as e:
        raise PolicyFileError(f"{policy.directory} does not fit this training run's networks: {e}") from None
    return train_state.replace(params=params, normalizer=policy.normalizer,
                               opt_state=ppo.make_optimizer(config).init(params))
