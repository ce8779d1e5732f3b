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

The 3x3 convolutions are computed as im2col (shifted slices) @ kernel by default
(``conv_impl="im2col"``): same result and parameters as ``nn.Conv``, but when the kernels are
vmapped per robot it stays a batched matmul, whereas ``lax.conv_general_dilated`` becomes a
grouped convolution whose kernel gradient XLA:CPU computes 7-15x slower (measured, N=2..6).
``conv_impl="banded"`` multiplies whole image rows by banded kernels instead (``banded_conv3x3``:
no 9-fold patches in memory, more multiply-adds). ``conv_impl="xla"`` selects
``lax.conv_general_dilated``; ``conv_impl="xla_per_robot"`` calls it once per robot with that
robot's kernels (N ungrouped convolutions, unrolled: no patches in memory, which on a GPU is
cuDNN's implicit GEMM), with the same parameters.

``matmul_dtype="bfloat16"`` runs every Dense and im2col or banded conv matmul with its operands rounded
to bf16 and the products accumulated and returned in float32 (forward and backward, see
``low_precision_matmul``); parameters, activations and everything downstream (log-probs,
losses) stay float32. ``"float32"`` is the plain path. The ``"xla"`` convs stay float32 with it.
``cnn_dtype="bfloat16"`` goes further in the height-scan CNNs only: their activations, im2col
patches and the cotangents between their layers are bf16 too (the CNNs' memory traffic is the
update's cost), on float32 parameters and weight gradients; the latent comes out float32. With
``"xla"`` and ``"xla_per_robot"`` the convolutions are then bf16 ``lax.conv`` calls (cuDNN's on a
GPU) with float32 accumulation and kernel gradients (``low_precision_conv3x3``).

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
import numpy as np
from jax import lax

#: Observation keys consumed by the networks (and normalized by the normalizer).
OBS_KEYS: tuple[str, str] = ("proprio", "height_scan")

ENCODER_MODES = ("per_robot", "shared")
CONV_IMPLS = ("im2col", "banded", "xla", "xla_per_robot")
CRITIC_SCANS = ("own", "actor", "shared")
MATMUL_DTYPES = ("float32", "bfloat16")
CNN_DTYPES = ("float32", "bfloat16")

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
    ``"banded"`` (image rows @ banded kernels: no 9-fold patches, ``banded_conv3x3``), ``"xla"``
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


def _same_padding(size: int, stride: int, k: int = 3) -> tuple[tuple[int, int], int]:
    """XLA/TF "SAME" padding: out = ceil(size / stride), extra padding goes to the high side."""
    out = -(-size // stride)
    total = max((out - 1) * stride + k - size, 0)
    return (total // 2, total - total // 2), out


def im2col_3x3(x: jax.Array, stride: int) -> jax.Array:
    """3x3 "SAME" patches by shifted strided slices: ``[B, H, W, C] -> [B, H', W', 9*C]``,
    features ordered ``(kh, kw, C)`` to match a ``[3, 3, C, F]`` (HWIO) kernel reshaped to ``[9C, F]``."""
    (ph, oh), (pw, ow) = _same_padding(x.shape[1], stride), _same_padding(x.shape[2], stride)
    xp = jnp.pad(x, ((0, 0), ph, pw, (0, 0)))
    cols = [
        xp[:, i : i + (oh - 1) * stride + 1 : stride, j : j + (ow - 1) * stride + 1 : stride, :]
        for i in range(3)
        for j in range(3)
    ]
    return jnp.concatenate(cols, axis=-1)


def _band_selection(size: int, stride: int) -> np.ndarray:
    """``S[kw, w_in, w_out] = 1`` where input column ``w_in`` is tap ``kw`` of output column ``w_out``
    ("SAME" padding: a tap on the padding has no input column and is dropped)."""
    (pad_low, _), out = _same_padding(size, stride)
    selection = np.zeros((3, size, out), np.float32)
    for kw in range(3):
        for w_out in range(out):
            if 0 <= (w_in := stride * w_out + kw - pad_low) < size:
                selection[kw, w_in, w_out] = 1
    return selection


def banded_kernels(kernel: jax.Array, width: int, stride: int) -> jax.Array:
    """A ``[3, 3, C, F]`` kernel as 3 banded matrices ``[3, W*C, W'*F]``: row ``kh``'s taps as one
    matmul of a whole image row (``W`` columns x ``C`` channels) to a whole output row."""
    selection = jnp.asarray(_band_selection(width, stride))
    c, f = kernel.shape[2:]
    return jnp.einsum("kio,hkcf->hicof", selection, kernel).reshape(3, width * c, -1)


def banded_conv3x3(x: jax.Array, kernel: jax.Array, stride: int, operands: str, out_dtype: str,
                   form: str | None = None) -> jax.Array:
    """3x3 "SAME" convolution ``[B, H, W, C] -> [B, H', W', F]`` as matmuls of whole image rows with
    banded kernels (``banded_kernels``): no 9-fold im2col patches. Two forms, the one moving fewer
    bytes by default (``form=None``):

    - ``"rows"``: each output row's 3 input rows side by side (patches 3/stride times the input)
      @ the 3 bands stacked; the first layer's (one input channel, 16 output) pick.
    - ``"blocks"``: the input's rows grouped ``stride`` at a time (a reshape: no patches) @ every
      band a block's rows feed, then each output row sums the products of the blocks it overlaps;
      the strided second layer's pick (products of about the input's size, not 2.25 times it).

    Both do more multiply-adds than im2col (the bands are mostly zeros), which a GPU's matrix
    units have to spare: the update's CNNs are bound by memory traffic (``docs/design.md``)."""
    b, h, w, c = x.shape
    pad_rows, out_rows = _same_padding(h, stride)
    bands = banded_kernels(kernel, w, stride)  # [3, W C, W' F]
    offsets = 2 // stride + 1  # the block-minus-output-row offsets d with a tap: kh = stride d + j
    blocks = out_rows + offsets - 1
    rows_size, blocks_size = out_rows * 3 * w * c, blocks * offsets * bands.shape[-1]  # values a sample
    if (form or ("rows" if rows_size <= blocks_size else "blocks")) == "rows":
        padded = jnp.pad(x.reshape(b, h, w * c), ((0, 0), pad_rows, (0, 0)))
        rows = jnp.concatenate([padded[:, kh : kh + (out_rows - 1) * stride + 1 : stride] for kh in range(3)], -1)
        y = matmul(rows, bands.reshape(3 * w * c, -1), operands, out_dtype)
    else:
        extra = stride * blocks - h - pad_rows[0]  # zero rows below: the high padding and the last block's rest
        padded = jnp.pad(x.reshape(b, h, w * c), ((0, 0), (pad_rows[0], max(extra, 0)), (0, 0)))[:, : stride * blocks]
        zeros = jnp.zeros_like(bands[0])
        block_kernel = jnp.stack([jnp.concatenate([bands[stride * d + j] if stride * d + j < 3 else zeros
                                                   for j in range(stride)]) for d in range(offsets)], axis=1)
        z = matmul(padded.reshape(b, blocks, stride * w * c), block_kernel.reshape(stride * w * c, -1), operands,
                   out_dtype).reshape(b, blocks, offsets, -1)
        # output row r = block r + d's product through its offset-d bands, summed in float32
        y = sum(z[:, d : d + out_rows, d].astype(jnp.float32) for d in range(offsets)).astype(out_dtype)
    return y.reshape(b, out_rows, -1, kernel.shape[-1])


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def low_precision_matmul(x: jax.Array, w: jax.Array, dtype, out_dtype=jnp.float32) -> jax.Array:
    """``x[..., K] @ w[K, F]`` for a float32 ``w``: operands rounded to ``dtype``, products
    accumulated in float32 and returned in ``out_dtype``, which is also ``x``'s dtype (float32, or
    bf16 activations). Its gradient does the same with the cotangent, so the backward matmuls also
    run in ``dtype``, ``x``'s cotangent comes back in ``out_dtype`` and the weight gradient is float32
    (plain autodiff would contract the cotangent with the rounded operands and round the gradients)."""
    return _low_precision_matmul_fwd(x, w, dtype, out_dtype)[0]


def _dot(a, b, contract_a, contract_b, out_dtype=jnp.float32):
    # a bf16 out_dtype is the dot's own output (float32 accumulation inside, as cuBLAS and XLA's
    # Triton gemms do): a float32 product then cast would be written out at twice the bytes first
    return lax.dot_general(a, b, ((contract_a, contract_b), ((), ())), preferred_element_type=out_dtype)


def _low_precision_matmul_fwd(x, w, dtype, out_dtype):
    if x.dtype != out_dtype:
        raise TypeError(f"low_precision_matmul: x is {x.dtype}, its product and cotangent {jnp.dtype(out_dtype)}")
    x_low, w_low = x.astype(dtype), w.astype(dtype)
    return _dot(x_low, w_low, (x.ndim - 1,), (0,), out_dtype), (x_low, w_low)


def _low_precision_matmul_bwd(dtype, out_dtype, residuals, g):
    x_low, w_low = residuals
    g_low = g.astype(dtype)
    batch_axes = tuple(range(g.ndim - 1))
    dx = _dot(g_low, w_low, (g.ndim - 1,), (1,), out_dtype)  # [..., F] . [K, F] -> [..., K]
    dw = _dot(x_low, g_low, batch_axes, batch_axes)  # [..., K] . [..., F] -> [K, F], float32
    return dx, dw


low_precision_matmul.defvjp(_low_precision_matmul_fwd, _low_precision_matmul_bwd)


def matmul(x: jax.Array, w: jax.Array, matmul_dtype: str, out_dtype: str = "float32") -> jax.Array:
    """``x @ w`` in ``matmul_dtype`` (one of ``MATMUL_DTYPES``; float32 is the plain ``@``), returned
    in ``out_dtype``, ``x``'s dtype (``CNN_DTYPES``)."""
    if matmul_dtype == out_dtype == "float32":
        return x @ w
    return low_precision_matmul(x, w, jnp.dtype(matmul_dtype), jnp.dtype(out_dtype))


#: lax.conv's layouts here: NHWC activations, HWIO kernels (``nn.Conv``'s)
CONV_SPECS = ("NHWC", "HWIO", "NHWC")


def _conv3x3(x: jax.Array, w: jax.Array, stride: int, out_dtype=None) -> jax.Array:
    return lax.conv_general_dilated(x, w, (stride, stride), "SAME", dimension_numbers=CONV_SPECS,
                                    preferred_element_type=out_dtype)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def low_precision_conv3x3(x: jax.Array, w: jax.Array, stride: int) -> jax.Array:
    """3x3 "SAME" ``lax.conv`` of a low-precision ``x`` (bf16) with a float32 kernel ``w`` rounded
    to ``x``'s dtype, accumulated in float32 and returned in ``x``'s dtype (cuDNN's implicit GEMM:
    no im2col patches). Its gradient: ``x``'s cotangent in ``x``'s dtype, the kernel's in float32.
    Not plain autodiff: that would round the kernel gradient to bf16, or, for a float32 output,
    convert ``x`` and run the backward convolutions in float32."""
    return _low_precision_conv_fwd(x, w, stride)[0]


def _low_precision_conv_fwd(x, w, stride):
    w_low = w.astype(x.dtype)
    return _conv3x3(x, w_low, stride, x.dtype), (x, w_low)


def _low_precision_conv_bwd(stride, residuals, g):
    x, w_low = residuals
    g = g.astype(x.dtype)
    dx = jax.vjp(lambda x: _conv3x3(x, w_low, stride, x.dtype), x)[1](g)[0]
    # dw[kh, kw, c, f] = sum over b, oh, ow of x_padded[b, s oh + kh, s ow + kw, c] g[b, oh, ow, f]: the
    # convolution of x (C as its batch, B as its feature) with g dilated by the stride (B in, F out)
    pads = [_same_padding(x.shape[1], stride)[0], _same_padding(x.shape[2], stride)[0]]
    dw = lax.conv_general_dilated(x, g, (1, 1), pads, rhs_dilation=(stride, stride),
                                  dimension_numbers=("CHWN", "IHWO", "HWNC"), preferred_element_type=jnp.float32)
    return dx, dw


low_precision_conv3x3.defvjp(_low_precision_conv_fwd, _low_precision_conv_bwd)


def add_bias(y: jax.Array, bias: jax.Array) -> jax.Array:
    """``y + bias`` in ``y``'s dtype for a float32 ``bias``. For bf16 ``y`` the sum is formed in
    float32 (fused, nothing float32 is stored) so that the bias gradient, a sum over every batch
    position, accumulates in float32: a bf16 add would make autodiff reduce it in bf16."""
    if y.dtype == bias.dtype:
        return y + bias
    return (y.astype(bias.dtype) + bias).astype(y.dtype)


def _dense_dot_general(lhs, rhs, dimension_numbers, precision=None, *, matmul_dtype: str):
    """``nn.Dense``'s contraction (last input axis with the kernel's first) through ``matmul``."""
    assert dimension_numbers == (((lhs.ndim - 1,), (0,)), ((), ())), dimension_numbers
    return matmul(lhs, rhs, matmul_dtype)


def dense(features: int, matmul_dtype: str = "float32", **kwargs) -> nn.Dense:
    """``nn.Dense(features, **kwargs)`` whose matmul runs in ``matmul_dtype`` (same parameters)."""
    if matmul_dtype == "float32":
        return nn.Dense(features, **kwargs)
    return nn.Dense(features, dot_general=functools.partial(_dense_dot_general, matmul_dtype=matmul_dtype),
                    **kwargs)


class Conv3x3(nn.Module):
    """3x3 "SAME" convolution, NHWC, with ``nn.Conv``'s parameters and init.

    ``impl="im2col"``: patches @ kernel (see the module docstring for why); ``"banded"``: image
    rows @ banded kernels (``banded_conv3x3``); ``"xla"``: ``lax.conv_general_dilated``. Each
    equals ``nn.Conv`` (tested). ``matmul_dtype`` applies to the im2col and banded matmuls only;
    ``cnn_dtype`` is the input's and the output's dtype (a bf16 one takes bf16 operands whatever
    ``matmul_dtype``; for ``"xla"``: ``low_precision_conv3x3``).
    """

    features: int
    strides: int = 1
    impl: str = "im2col"
    matmul_dtype: str = "float32"
    cnn_dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cin = x.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (3, 3, cin, self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        operands = self.matmul_dtype if self.cnn_dtype == "float32" else self.cnn_dtype  # of a matmul conv
        if self.impl == "im2col":
            y = matmul(im2col_3x3(x, self.strides), kernel.reshape(9 * cin, self.features), operands,
                       self.cnn_dtype)
        elif self.impl == "banded":
            y = banded_conv3x3(x, kernel, self.strides, operands, self.cnn_dtype)
        elif self.impl in ("xla", "xla_per_robot"):  # one robot's (or a shared) conv: the same call
            y = (_conv3x3(x, kernel, self.strides) if self.cnn_dtype == "float32"
                 else low_precision_conv3x3(x, kernel, self.strides))
        else:
            raise ValueError(f"conv impl must be one of {CONV_IMPLS}, got {self.impl!r}")
        return add_bias(y, bias)


class LowPrecisionDense(nn.Module):
    """``nn.Dense``'s parameters and init (name it as the ``nn.Dense`` it stands for) on ``dtype``
    inputs: the product (``matmul``) and the output in ``dtype``, the weight gradients float32.
    Not ``nn.Dense(dtype=...)``: that casts the kernel before the matmul, so its gradient is bf16."""

    features: int
    dtype: str = "bfloat16"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        return add_bias(matmul(x, kernel, self.dtype, self.dtype), bias)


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
