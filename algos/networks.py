"""Actor-critic networks for the centralized multi-robot policy (Flax **linen**).

Linen was chosen over nnx because parameters then are a plain nested dict, which keeps the
train state a simple pytree (jit / shard_map / msgpack serialization need nothing special)
and ``nn.vmap`` gives per-robot parameter sets without any Python loop over robots.

Observation contract (batch dims ``[...]``, usually ``[B]``; the spec is
``newtoncarry.mdp.observations``):

- ``obs["proprio"]``:     ``[..., 6 + 58*N]`` float32 (command, payload gravity, N robot blocks)
- ``obs["height_scan"]``: ``[..., N, 24, 12]`` float32
- any other key is ignored by the networks.

N is read from ``height_scan.shape[-3]`` at init time; nothing assumes a particular N.

Architecture (actor and critic are identical trunks with separate weights):

Height-scan encoder, per robot, input ``24x12x1``:
    1. ``Conv 3x3, 16 ch, stride 1, SAME``  -> ``24x12x16``, ReLU
    2. ``Conv 3x3, 32 ch, stride 2, SAME``  -> ``12x6x32``,  ReLU
    3. flatten (2304) -> ``Dense 64``       -> ``64``,       ReLU  (the latent)
Encoder modes:
    - ``"per_robot"`` (paper): N separate encoder parameter sets, implemented with ``nn.vmap``
      over the robot axis (``variable_axes={"params": 0}``), so every CNN parameter has a
      leading axis of size N.
    - ``"shared"``: one encoder applied to every robot (robots folded into the batch).
Trunk: ``concat(proprio, latent_1..latent_N)`` (``6 + 58N + 64N``) -> MLP ``[512, 256, 128]``, ELU.
Heads:
    - actor:  ``Dense(action_dim)`` means + a state-independent learned ``log_std[action_dim]``
      (initialized to ``init_log_std``); the mean layer uses orthogonal(0.01) init so the
      initial policy mean is ~0,
    - critic: ``Dense(1)`` value (orthogonal(1.0) init); with ``critic_scan="actor"`` or
      ``"shared"`` its trunk has no CNNs and reads the actor's latents (``critic_on_actor_latents``).
Other layers use Flax defaults (LeCun-normal kernels, zero biases).

The height-scan CNNs' convolutions and every Dense layer come from ``algos.layers``
(``conv_impl``: im2col, banded or ``lax.conv``; ``matmul_dtype`` / ``cnn_dtype``: bf16 operands and
activations with float32 parameters and accumulation), the same parameters in every setting.

Channel / latent / hidden sizes are constructor arguments defaulting to the paper values so
that tests can run small models; the layer structure is fixed.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable, Mapping, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

from algos.layers import CNN_DTYPES, CONV_IMPLS, MATMUL_DTYPES, Conv3x3, LowPrecisionDense, dense

#: Observation keys consumed by the networks (and normalized by the normalizer).
OBS_KEYS: tuple[str, str] = ("proprio", "height_scan")

ENCODER_MODES = ("per_robot", "shared")
CRITIC_SCANS = ("own", "actor", "shared")

Params = Any  # nested dict of arrays: {"actor": {...}, "critic": {...}}
Obs = Mapping[str, jax.Array]

#: the critic's input under ``critic_scan="actor"``: the actor's scan latents, ``[..., N, latent]``
SCAN_LATENTS = "scan_latents"
#: where linen puts the actor's scan encoders in its parameters (the modules' default names)
ACTOR_ENCODER_PATH = ("Trunk_0", "ScanEncoders_0")

SAVED_BEFORE_FAST_DEFAULTS = {"matmul_dtype": "float32", "cnn_dtype": "float32", "conv_impl": "im2col",
                              "critic_scan": "own"}
"""The values of the fields whose defaults became the fast ones: a saved config without such a
field predates it and was trained with this value."""


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """Actor and critic settings (``PPOConfig.network``; defaults: the paper's network, computed
    in bf16 with banded convolutions and one scan encoder for actor and critic, which learn as
    the float32 paper networks at twice the update speed: ``docs/results/README.md``, "Fast
    defaults")."""

    init_log_std: float = math.log(0.5)
    """Initial log std of the Gaussian policy: log(0.5), std 0.5 (rsl_rl starts at 1.0). With
    the arm's smaller action scale the legs can explore at this std without saturating the arm
    torques (``python -m eval.diagnose.reward_signal``); at 0.25 the legs only jitter and no step appears
    (``docs/design.md``)."""
    policy_arch: str = "per_robot"
    """``"per_robot"``: the paper's network (this module), its input width fixed by N;
    ``"set"`` or ``"decentralized"``: one token per robot, the same parameters for any N
    (``algos.set_networks``)."""
    encoder_mode: str = "per_robot"
    """Height-scan encoder of the per_robot arch: ``"per_robot"`` (N parameter sets, paper) or
    ``"shared"``. The set archs always share one encoder."""
    hidden_sizes: tuple[int, ...] = (512, 256, 128)
    """ELU MLP widths of actor and critic trunks."""
    latent_dim: int = 64
    """Per-robot height-scan latent size."""
    conv_channels: tuple[int, int] = (16, 32)
    """Channels of the two height-scan conv layers."""
    conv_impl: str = "banded"
    """Conv implementation: ``"im2col"`` (patches @ kernel, fast per-robot gradients),
    ``"banded"`` (image rows @ banded kernels: no 9-fold patches, ``layers.banded_conv3x3``), ``"xla"``
    (``lax.conv``; per robot a grouped convolution) or ``"xla_per_robot"`` (``lax.conv`` robot by
    robot: ungrouped, no patches in memory). The same parameters and results in every one."""
    set_mixing: str = "attention"
    """How the set arch's robots exchange information: ``"attention"`` (multi-head
    self-attention) or ``"pool"`` (masked mean/max pooling); also the decentralized critic's."""
    set_layers: int = 2
    """Mixing blocks of the set arch (and of the decentralized critic)."""
    set_heads: int = 4
    """Attention heads; must divide ``hidden_sizes[-1]`` (the token width)."""
    matmul_dtype: str = "bfloat16"
    """Dense / im2col-conv matmuls of actor and critic: ``"float32"`` or ``"bfloat16"`` (bf16
    operands, float32 parameters, accumulation and outputs)."""
    cnn_dtype: str = "bfloat16"
    """The height-scan CNNs' activations: ``"float32"`` (their matmuls follow ``matmul_dtype``) or
    ``"bfloat16"`` (bf16 patches, products, ReLUs and cotangents between the layers; float32
    parameters, weight gradients and latents)."""
    critic_scan: str = "shared"
    """Height-scan latents of the critic (every arch): ``"own"`` (its own CNNs, the paper's
    identical networks), ``"actor"`` (the actor's latents, with no gradient from the value loss:
    the CNNs are the update's cost, so half the CNN work; ``docs/results/README.md``) or
    ``"shared"`` (the actor's latents, trained by the value loss too: one encoder for both, as in
    PPO codebases with a shared trunk; the same cost as ``"actor"``)."""


class HeightScanEncoder(nn.Module):
    """CNN for one robot's height scan: ``[B, H, W] -> [B, latent_dim]`` (float32), its
    activations in ``cnn_dtype``."""

    conv_channels: tuple[int, int] = (16, 32)
    latent_dim: int = 64
    conv_impl: str = "im2col"
    matmul_dtype: str = "float32"
    cnn_dtype: str = "float32"

    @nn.compact
    def __call__(self, scan: jax.Array) -> jax.Array:
        conv = functools.partial(Conv3x3, impl=self.conv_impl, matmul_dtype=self.matmul_dtype, cnn_dtype=self.cnn_dtype)
        x = scan.astype(self.cnn_dtype)[..., None]  # [B, 24, 12, 1]: single input channel
        x = nn.relu(conv(self.conv_channels[0], 1)(x))  # [B, 24, 12, 16]
        x = nn.relu(conv(self.conv_channels[1], 2)(x))  # [B, 12, 6, 32]
        x = x.reshape(x.shape[0], -1)  # [B, 12*6*32]
        if self.cnn_dtype == "float32":
            latent = dense(self.latent_dim, self.matmul_dtype)
        else:  # the same parameters as the float32 path's nn.Dense
            latent = LowPrecisionDense(self.latent_dim, self.cnn_dtype, name="Dense_0")
        return nn.relu(latent(x)).astype(jnp.float32)


class ScanEncoders(nn.Module):
    """Encode all robots' scans: ``[B, N, H, W] -> [B, N, latent_dim]``."""

    mode: str = "per_robot"
    conv_channels: tuple[int, int] = (16, 32)
    latent_dim: int = 64
    conv_impl: str = "im2col"
    matmul_dtype: str = "float32"
    cnn_dtype: str = "float32"

    @nn.compact
    def __call__(self, scans: jax.Array) -> jax.Array:
        encoder = dict(conv_channels=self.conv_channels, latent_dim=self.latent_dim, conv_impl=self.conv_impl,
                       matmul_dtype=self.matmul_dtype, cnn_dtype=self.cnn_dtype)
        if self.mode == "per_robot":
            # vmap over the robot axis with params split along a new leading axis: N distinct
            # parameter sets, one fused batched computation (no Python loop over robots).
            vmapped = nn.vmap(
                HeightScanEncoder,
                in_axes=1,
                out_axes=1,
                variable_axes={"params": 0},
                split_rngs={"params": True},
            )
            encoders = vmapped(**encoder, name="per_robot")
            if self.conv_impl != "xla_per_robot" or self.is_initializing():
                return encoders(scans)  # the same initial parameters for every conv_impl
            # robot by robot: under nn.vmap, lax.conv with a per-robot kernel becomes one grouped
            # convolution (slow on both XLA:CPU and cuDNN); N plain ones need no grouping
            params = self.variables["params"]["per_robot"]
            encoder_of_one = HeightScanEncoder(**encoder)
            return jnp.stack([encoder_of_one.apply({"params": jax.tree.map(lambda p: p[i], params)}, scans[:, i])
                              for i in range(scans.shape[1])], axis=1)
        if self.mode == "shared":
            b, n = scans.shape[:2]
            # Fold robots into the batch: one parameter set sees every robot's scan.
            lat = HeightScanEncoder(**encoder, name="shared")(scans.reshape(b * n, *scans.shape[2:]))
            return lat.reshape(b, n, -1)
        raise ValueError(f"encoder mode must be one of {ENCODER_MODES}, got {self.mode!r}")


class _TrunkSettings(nn.Module):
    """The trunk's settings, shared by ``Trunk`` and the heads that build one."""

    encoder_mode: str = "per_robot"
    conv_channels: tuple[int, int] = (16, 32)
    latent_dim: int = 64
    hidden_sizes: tuple[int, ...] = (512, 256, 128)
    conv_impl: str = "im2col"
    matmul_dtype: str = "float32"
    encode_scans: bool = True
    """False: read the latents ``obs[SCAN_LATENTS]`` ``[..., N, latent_dim]`` (another trunk's)."""
    cnn_dtype: str = "float32"

    def trunk_settings(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(_TrunkSettings)
                if f.name not in ("parent", "name")}


class Trunk(_TrunkSettings):
    """Encoders + MLP: obs with batch dims ``[...]`` -> features ``[..., hidden_sizes[-1]]``."""

    @nn.compact
    def __call__(self, obs: Obs) -> jax.Array:
        proprio = obs["proprio"]
        batch_shape = proprio.shape[:-1]
        # Flatten arbitrary leading batch dims ([W] in rollouts, [T, W] in evaluation, ...).
        proprio = proprio.reshape(-1, proprio.shape[-1])
        if self.encode_scans:
            latents = ScanEncoders(
                self.encoder_mode, self.conv_channels, self.latent_dim, self.conv_impl, self.matmul_dtype,
                self.cnn_dtype
            )(obs["height_scan"].reshape(-1, *obs["height_scan"].shape[-3:]))
        else:
            latents = obs[SCAN_LATENTS].reshape(proprio.shape[0], -1)
        x = jnp.concatenate([proprio, latents.reshape(latents.shape[0], -1)], axis=-1)
        for size in self.hidden_sizes:
            x = nn.elu(dense(size, self.matmul_dtype)(x))
        return x.reshape(*batch_shape, x.shape[-1])


class _Head(_TrunkSettings):
    """Trunk settings shared by the actor and the critic (each builds its own Trunk, so
    the two networks have separate weights, as in the paper)."""

    def features(self, obs: Obs) -> jax.Array:
        return Trunk(**self.trunk_settings())(obs)


class Actor(_Head):
    """Gaussian policy head: obs -> (mean ``[..., A]``, log_std ``[A]``)."""

    action_dim: int = 0
    init_log_std: float = 0.0

    @nn.compact
    def __call__(self, obs: Obs) -> tuple[jax.Array, jax.Array]:
        x = self.features(obs)
        # Small output init so the initial policy mean is ~0 and exploration is set by log_std.
        mean = dense(self.action_dim, self.matmul_dtype, kernel_init=nn.initializers.orthogonal(0.01))(x)
        log_std = self.param(
            "log_std", nn.initializers.constant(self.init_log_std), (self.action_dim,)
        )
        return mean, log_std


class Critic(_Head):
    """Value head: obs -> value ``[...]``."""

    @nn.compact
    def __call__(self, obs: Obs) -> jax.Array:
        return dense(1, self.matmul_dtype, kernel_init=nn.initializers.orthogonal(1.0))(self.features(obs))[..., 0]


@dataclasses.dataclass(frozen=True)
class Networks:
    """Pure functions of the actor-critic. ``params = {"actor": ..., "critic": ...}``.

    - ``init(key, obs) -> params``: ``obs`` is an example batch (any batch size >= 1).
    - ``actor(params, obs) -> (mean [..., A], log_std [A])``
    - ``critic(params, obs) -> value [...]``
    - ``actor_and_critic(params, obs) -> (mean, log_std, value)``: both in one pass (the loss's)
    """

    init: Callable[[jax.Array, Obs], Params]
    actor: Callable[[Params, Obs], tuple[jax.Array, jax.Array]]
    critic: Callable[[Params, Obs], jax.Array]
    action_dim: int
    encoder_mode: str
    obs_keys: tuple[str, ...] = OBS_KEYS
    """Observations the networks read (what a rollout stores)."""
    optional_obs_keys: tuple[str, ...] = ()
    """Observations read when the env gives them (a mask of absent robots)."""
    per_robot_keys: tuple[str, ...] = ()
    """Inputs ``[..., N, ...]`` whose robot count may differ from the training team's: the
    parameters do not depend on N (empty here: this trunk's input width is ``6 + 122 N``)."""
    joint: Callable[[Params, Obs], tuple[jax.Array, jax.Array, jax.Array]] | None = None
    """``actor_and_critic`` where the two share work (a critic on the actor's latents); else the two calls."""

    def actor_and_critic(self, params: Params, obs: Obs) -> tuple[jax.Array, jax.Array, jax.Array]:
        if self.joint is not None:
            return self.joint(params, obs)
        mean, log_std = self.actor(params, obs)
        return mean, log_std, self.critic(params, obs)

    def select_obs(self, obs: Obs) -> dict:
        """The observations these networks read, out of everything the env gives."""
        return {k: obs[k] for k in self.obs_keys + tuple(k for k in self.optional_obs_keys if k in obs)}


def make_networks(
    action_dim: int,
    encoder_mode: str = "per_robot",
    init_log_std: float = 0.0,
    hidden_sizes: Sequence[int] = (512, 256, 128),
    latent_dim: int = 64,
    conv_channels: Sequence[int] = (16, 32),
    conv_impl: str = "im2col",
    matmul_dtype: str = "float32",
    critic_scan: str = "own",
    cnn_dtype: str = "float32",
) -> Networks:
    """Build the actor-critic. ``action_dim`` is ``16*N`` for the real env."""
    check_choice("critic_scan", critic_scan, CRITIC_SCANS)
    check_choice("encoder_mode", encoder_mode, ENCODER_MODES)
    check_choice("conv_impl", conv_impl, CONV_IMPLS)
    check_dtypes(matmul_dtype, cnn_dtype)
    trunk_kw = dict(
        encoder_mode=encoder_mode,
        conv_channels=tuple(conv_channels),
        latent_dim=latent_dim,
        hidden_sizes=tuple(hidden_sizes),
        conv_impl=conv_impl,
        matmul_dtype=matmul_dtype,
        cnn_dtype=cnn_dtype,
    )
    actor = Actor(action_dim=action_dim, init_log_std=init_log_std, **trunk_kw)
    critic = Critic(encode_scans=critic_scan == "own", **trunk_kw)
    init, actor_fn, critic_fn = actor_critic_functions(actor, critic, OBS_KEYS)
    joint = None
    if critic_scan != "own":
        encoders = ScanEncoders(encoder_mode, tuple(conv_channels), latent_dim, conv_impl, matmul_dtype, cnn_dtype)
        init, actor_fn, critic_fn, joint = critic_on_actor_latents(init, actor_fn, critic_fn, actor, encoders,
                                                                   train_encoder=critic_scan == "shared")
    return Networks(init, actor_fn, critic_fn, action_dim, encoder_mode, joint=joint)


def check_choice(name: str, value: str, choices: Sequence[str]) -> None:
    """One ``ValueError`` naming the setting, for a ``value`` that is not one of ``choices``."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {tuple(choices)}, got {value!r}")


def check_dtypes(matmul_dtype: str, cnn_dtype: str) -> None:
    """One ``ValueError`` naming the field for a ``matmul_dtype`` or ``cnn_dtype`` the networks do not take."""
    check_choice("matmul_dtype", matmul_dtype, MATMUL_DTYPES)
    check_choice("cnn_dtype", cnn_dtype, CNN_DTYPES)


def critic_on_actor_latents(init, actor_apply, critic_apply, actor: nn.Module, encoders: "ScanEncoders",
                            encoder_path: tuple[str, ...] = ACTOR_ENCODER_PATH, train_encoder: bool = False,
                            scans_of: Callable[[Obs], jax.Array] = lambda obs: obs["height_scan"]):
    """``(init, actor_apply, critic_apply, actor_and_critic)`` whose critic reads the actor's scan
    latents, recomputed from its parameters at ``encoder_path`` on ``scans_of(obs)`` (the scans the
    actor's encoders see), held out of the value loss's gradient by ``stop_gradient`` unless
    ``train_encoder`` (``critic_scan="shared"``).
    ``actor_and_critic`` runs the encoders once for both heads and feeds the actor its latents
    (``actor`` without its encoders): XLA merges two identical forward passes, but not the two
    backward passes that separate ``actor_apply`` and ``critic_apply`` calls give a shared encoder."""
    actor_on_latents = actor.clone(encode_scans=False)  # the same parameters, its encoders' unread

    def latents(params: Params, obs: Obs) -> jax.Array:
        scans = scans_of(obs)
        encoder_params = functools.reduce(lambda tree, name: tree[name], encoder_path, params["actor"])
        flat = encoders.apply({"params": encoder_params}, scans.reshape(-1, *scans.shape[-3:]))
        return flat.reshape(*scans.shape[:-2], -1)

    def for_critic(latents: jax.Array) -> jax.Array:
        return latents if train_encoder else lax.stop_gradient(latents)

    def init_with_latents(key: jax.Array, obs: Obs) -> Params:
        return init(key, {**obs, SCAN_LATENTS: jnp.zeros((*obs["height_scan"].shape[:-2], encoders.latent_dim))})

    def critic_on_latents(params: Params, obs: Obs) -> jax.Array:
        return critic_apply(params, {**obs, SCAN_LATENTS: for_critic(latents(params, obs))})

    def actor_and_critic(params: Params, obs: Obs) -> tuple[jax.Array, jax.Array, jax.Array]:
        scan_latents = latents(params, obs)
        mean, log_std = actor_on_latents.apply({"params": params["actor"]}, {**obs, SCAN_LATENTS: scan_latents})
        return mean, log_std, critic_apply(params, {**obs, SCAN_LATENTS: for_critic(scan_latents)})

    return init_with_latents, actor_apply, critic_on_latents, actor_and_critic


def actor_critic_functions(actor: nn.Module, critic: nn.Module, obs_keys: Sequence[str]):
    """``(init, actor_apply, critic_apply)`` of :class:`Networks` for two linen modules that
    each take the observation dict; ``init`` reads only ``obs_keys``."""

    def init(key: jax.Array, obs: Obs) -> Params:
        obs = {k: obs[k] for k in obs_keys} | ({SCAN_LATENTS: obs[SCAN_LATENTS]} if SCAN_LATENTS in obs else {})
        k_actor, k_critic = jax.random.split(key)
        return {
            "actor": actor.init(k_actor, obs)["params"],
            "critic": critic.init(k_critic, obs)["params"],
        }

    def actor_apply(params: Params, obs: Obs) -> tuple[jax.Array, jax.Array]:
        return actor.apply({"params": params["actor"]}, obs)

    def critic_apply(params: Params, obs: Obs) -> jax.Array:
        return critic.apply({"params": params["critic"]}, obs)

    return init, actor_apply, critic_apply
