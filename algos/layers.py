"""The actor-critic's layers: 3x3 "SAME" convolutions and Dense layers with ``nn.Conv``'s and
``nn.Dense``'s parameters, computed in several ways and precisions (``algos.networks`` builds on them).

The 3x3 convolutions are computed as im2col (shifted slices) @ kernel by default
(``conv_impl="im2col"``): same result and parameters as ``nn.Conv``, but when the kernels are
vmapped per robot it stays a batched matmul, whereas ``lax.conv_general_dilated`` becomes a
grouped convolution whose kernel gradient XLA:CPU computes several times slower
(``docs/design.md``).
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
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

CONV_IMPLS = ("im2col", "banded", "xla", "xla_per_robot")
MATMUL_DTYPES = ("float32", "bfloat16")
CNN_DTYPES = ("float32", "bfloat16")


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
