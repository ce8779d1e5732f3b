"""The bf16 height-scan CNNs (``network.cnn_dtype="bfloat16"``): bf16 activations, patches and
cotangents inside the CNNs, float32 parameters, weight gradients and latents; checked against the
float32 CNN on the same parameters, and in the traced program."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from algos.ppo_config import PPOConfig, make_networks_from_config
from algos.networks import NetworkConfig, ScanEncoders
from tests.test_bf16 import full_batch_loss, scaled_close, toy_rollout
from tests.test_set_policy import team_obs
from tests.toy_env import ToyCarryEnv, fast_jit, tiny_config

BF16, F32 = jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float32)
RTOL = 3e-2  # of the output's scale: bf16 activations round at 2^-9 relative, a few times over


def _eqns(jaxpr):
    """Every equation of ``jaxpr`` and of the jaxprs inside its equations (custom_jvp/vjp calls, pjit)."""
    for eqn in jaxpr.eqns:
        yield eqn
        for value in eqn.params.values():
            for sub in value if isinstance(value, (tuple, list)) else (value,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    yield from _eqns(inner)


def _ops(fn, *args, name: str) -> list[tuple[tuple, object]]:
    """``(operand dtypes, output dtype)`` of every ``name`` equation in ``fn``'s jaxpr."""
    return [(tuple(v.aval.dtype for v in e.invars), e.outvars[0].aval.dtype)
            for e in _eqns(jax.make_jaxpr(fn)(*args).jaxpr) if e.primitive.name == name]


def _encoders(mode, cnn_dtype, matmul_dtype="float32"):
    return ScanEncoders(mode, (4, 8), 8, "im2col", matmul_dtype, cnn_dtype)


SCANS = np.random.default_rng(0).normal(size=(6, 3, 24, 12)).astype(np.float32)


@functools.cache
def _params(mode):
    params = fast_jit(_encoders(mode, "float32").init)(jax.random.PRNGKey(0), SCANS)
    # nonzero biases, so that the bias add is tested too
    return jax.tree_util.tree_map_with_path(lambda path, x: x + 0.1 if "bias" in jax.tree_util.keystr(path) else x,
                                            params)


def test_a_config_saved_before_the_field_loads_the_float32_cnn():
    """The fast default is the bf16 CNN; a policy.json written before the field trained in float32."""
    assert NetworkConfig().cnn_dtype == "bfloat16"
    saved = PPOConfig().to_dict()
    del saved["network"]["cnn_dtype"]
    float32_cnn = dataclasses.replace(PPOConfig().network, cnn_dtype="float32")
    assert PPOConfig.from_dict(saved) == dataclasses.replace(PPOConfig(), network=float32_cnn)
    # the module built without the field (as before it) is the explicit float32 one, bit for bit
    params = _params("per_robot")
    before = fast_jit(ScanEncoders("per_robot", (4, 8), 8).apply)(params, SCANS)
    np.testing.assert_array_equal(fast_jit(_encoders("per_robot", "float32").apply)(params, SCANS), before)
    # and it casts nothing: float32 products of float32 operands; bf16 only where matmul_dtype asks
    assert _ops(_encoders("per_robot", "float32").apply, params, SCANS, name="dot_general") == [((F32, F32), F32)] * 3
    for matmul_dtype in ("float32", "bfloat16"):
        nets = make_networks_from_config(tiny_config(matmul_dtype=matmul_dtype, cnn_dtype="float32",
                                                     conv_impl="im2col"), 32)
        obs = {"proprio": np.ones((2, 6 + 58 * 2), np.float32), "height_scan": SCANS[:2, :2]}
        abstract = jax.eval_shape(nets.init, jax.random.PRNGKey(0), obs)
        jaxpr = str(jax.make_jaxpr(lambda p, o: (nets.actor(p, o), nets.critic(p, o)))(abstract, obs))
        assert ("bf16" in jaxpr) == (matmul_dtype == "bfloat16")
        assert _ops(nets.actor, abstract, obs, name="dot_general")[0] == ((jnp.dtype(matmul_dtype),) * 2, F32)


@pytest.mark.parametrize("mode", ["per_robot", "shared"])
def test_bf16_encoder_latents_are_float32_and_close_to_the_float32_encoders(mode):
    params = _params(mode)
    bf16 = _encoders(mode, "bfloat16")
    assert jax.tree.structure(fast_jit(bf16.init)(jax.random.PRNGKey(0), SCANS)) == jax.tree.structure(params)
    want = fast_jit(_encoders(mode, "float32").apply)(params, SCANS)
    got = fast_jit(bf16.apply)(params, SCANS)
    assert got.dtype == F32 and got.shape == want.shape == (6, 3, 8)
    assert not np.array_equal(got, want)  # the bf16 path is taken
    scaled_close(got, want, RTOL)


def test_bf16_cnn_activations_products_and_cotangents_are_bf16():
    """The traced program: every CNN matmul takes bf16 operands and gives a bf16 product, except
    the weight gradients (float32); the ReLUs and their backward selects run on bf16 arrays; the
    bias gradients are float32 sums."""
    for mode in ("per_robot", "shared"):
        params, enc = _params(mode), _encoders(mode, "bfloat16")
        assert _ops(enc.apply, params, SCANS, name="dot_general") == [((BF16, BF16), BF16)] * 3  # conv, conv, dense
        assert _ops(enc.apply, params, SCANS, name="max") == [((BF16, BF16), BF16)] * 3  # the ReLUs

        def loss(p):
            return jnp.sum(enc.apply(p, SCANS) ** 2)

        dots = _ops(jax.grad(loss), params, name="dot_general")
        assert all(operands == (BF16, BF16) for operands, _ in dots), dots
        # forward 3, input cotangents 3 (bf16), weight gradients 3 (float32)
        assert sorted(str(out) for _, out in dots) == ["bfloat16"] * 6 + ["float32"] * 3, dots
        selects = _ops(jax.grad(loss), params, name="select_n")
        assert len(selects) == 3 and all(out == BF16 for _, out in selects), selects
        sums = _ops(jax.grad(loss), params, name="reduce_sum")  # the bias gradients' (and the loss's)
        assert len(sums) > 3 and all(ops == (F32,) for ops, _ in sums), sums
        assert all(g.dtype == F32 for g in jax.tree.leaves(jax.eval_shape(jax.grad(loss), params)))
    # matmul_dtype alone leaves the activations float32: bf16 operands, float32 products
    dots = _ops(_encoders("shared", "float32", "bfloat16").apply, _params("shared"), SCANS, name="dot_general")
    assert dots == [((BF16, BF16), F32)] * 3


#: the float32 network the bf16 CNNs are compared with: float32 matmuls, the critic's own CNNs
FLOAT32_REST = dict(num_envs=8, num_steps=4, matmul_dtype="float32", critic_scan="own")


@pytest.fixture(scope="module")
def rollout():
    configs = {d: tiny_config(cnn_dtype=d, **FLOAT32_REST) for d in ("float32", "bfloat16")}
    nets = {d: make_networks_from_config(c, 16 * 2) for d, c in configs.items()}
    ts, batch = toy_rollout(configs["float32"], nets["float32"])
    return dict(configs=configs, nets=nets, ts=ts, batch=batch)


def test_ppo_loss_gradients_are_float32_and_point_as_the_float32_cnns(rollout):
    ts, batch, config = rollout["ts"], rollout["batch"], rollout["configs"]["float32"]
    grads = {d: fast_jit(jax.grad(lambda p, n=n: full_batch_loss(config, n, p, ts, batch)))(ts.params)
             for d, n in rollout["nets"].items()}
    flat32, flat16 = (jax.tree_util.tree_flatten_with_path(grads[d])[0] for d in ("float32", "bfloat16"))
    cnn_leaves = 0
    for (path, g32), (_, g16) in zip(flat32, flat16):
        assert g16.dtype == F32, path
        if "ScanEncoders_0" in jax.tree_util.keystr(path):  # the actor's and the critic's CNNs
            cnn_leaves += 1
            g32, g16 = np.ravel(g32), np.ravel(g16)
            cosine = float(g32 @ g16 / (np.linalg.norm(g32) * np.linalg.norm(g16)))
            assert cosine > 0.99 and not np.array_equal(g32, g16), (jax.tree_util.keystr(path), cosine)
    assert cnn_leaves == 2 * 6  # 2 CNNs x (2 convs + dense) x (kernel, bias)


def test_the_banded_cnns_ppo_gradient_is_im2cols_and_in_bf16_points_the_same_way(rollout):
    """``conv_impl="banded"`` in the whole PPO loss on a toy rollout: in float32 the gradient is
    im2col's up to float rounding; with bf16 CNNs every leaf is float32 and points as the float32
    gradient does."""
    ts, batch, config = rollout["ts"], rollout["batch"], rollout["configs"]["float32"]
    nets = {(impl, d): make_networks_from_config(tiny_config(cnn_dtype=d, conv_impl=impl, **FLOAT32_REST), 16 * 2)
            for impl, d in (("im2col", "float32"), ("banded", "float32"), ("banded", "bfloat16"))}
    grads = {k: jax.tree.leaves(fast_jit(jax.grad(lambda p, n=n: full_batch_loss(config, n, p, ts, batch)))(ts.params))
             for k, n in nets.items()}
    for g_im2col, g_banded, g_bf16 in zip(*grads.values()):
        scaled_close(g_banded, g_im2col, 1e-4)
        assert g_bf16.dtype == F32
    flat = {k: np.concatenate([np.ravel(g) for g in v]) for k, v in grads.items()}
    want, got = flat[("im2col", "float32")], flat[("banded", "bfloat16")]
    assert float(want @ got / (np.linalg.norm(want) * np.linalg.norm(got))) > 0.99 and not np.array_equal(want, got)


@pytest.mark.parametrize("arch, critic_scan", [("per_robot", "shared"), ("per_robot", "actor"), ("set", "actor")])
def test_every_arch_and_critic_scan_runs_its_cnns_in_bf16(arch, critic_scan):
    """Actor and critic outputs stay float32 and near the float32 CNNs' on the same parameters,
    and every CNN in them, the critic's own or the actor's that it reads, has bf16 products (the
    decentralized arch is the set arch's modules with no actor mixing)."""
    # one pooling block: the set arch's mixing is not what is tested, its compile time is
    config = dict(policy_arch=arch, critic_scan=critic_scan, set_mixing="pool", set_layers=1)
    nets = {d: make_networks_from_config(tiny_config(cnn_dtype=d, **config), 16 * 3)
            for d in ("float32", "bfloat16")}
    if arch == "per_robot":
        obs = {"proprio": np.random.default_rng(1).normal(size=(4, 6 + 58 * 3)).astype(np.float32),
               "height_scan": SCANS[:4]}
    else:
        obs = team_obs(3, batch=4, seed=2)
    params = fast_jit(nets["float32"].init)(jax.random.PRNGKey(0), obs)
    out = {d: fast_jit(lambda p, o, n=n: (n.actor(p, o)[0], n.critic(p, o)))(params, obs) for d, n in nets.items()}
    for got, want in zip(out["bfloat16"], out["float32"]):
        assert got.dtype == F32 and not np.array_equal(got, want)
        scaled_close(got, want, RTOL)
    for head in ("actor", "critic"):
        fn = getattr(nets["bfloat16"], head)
        bf16_products = [d for d in _ops(fn, params, obs, name="dot_general") if d[1] == BF16]
        assert len(bf16_products) == 3, (head, bf16_products)  # the two convs and the latent layer


def test_residuals_and_counted_bytes_of_the_paper_cnns_shrink():
    """What the forward pass keeps for the backward (the activations' memory) and JAX's program's
    bytes (XLA's count before the backend's optimizations), paper sizes, N = 4, 64 teams: the bf16
    CNNs keep and move less than the bf16 matmuls alone. Not XLA:CPU's compiled temp or count:
    the CPU computes bf16 concatenates, pads and dots in float32 temporaries, so its buffers and
    counted bytes do not shrink (``eval.perf.profile_iteration --memory-only``); a GPU keeps them bf16."""
    scans = jax.ShapeDtypeStruct((64, 4, 24, 12), jnp.float32)
    cotangent = jax.ShapeDtypeStruct((64, 4, 64), jnp.float32)
    residuals, counted = {}, {}
    for name, (matmul_dtype, cnn_dtype) in {"float32": ("float32", "float32"), "matmul": ("bfloat16", "float32"),
                                            "cnn": ("bfloat16", "bfloat16")}.items():
        enc = ScanEncoders("per_robot", (16, 32), 64, "im2col", matmul_dtype, cnn_dtype)
        params = jax.eval_shape(enc.init, jax.random.PRNGKey(0), scans)
        vjp = jax.eval_shape(lambda p, s: jax.vjp(lambda p: enc.apply(p, s), p)[1], params, scans)
        residuals[name] = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(vjp))
        grad = jax.jit(lambda p, s, c: jax.vjp(lambda p: enc.apply(p, s), p)[1](c))
        counted[name] = grad.lower(params, scans, cotangent).cost_analysis()["bytes accessed"]
    print(f"residual MB {({k: round(v / 1e6, 1) for k, v in residuals.items()})}, "
          f"counted MB {({k: round(v / 1e6) for k, v in counted.items()})}")  # shown with pytest -s
    assert residuals["cnn"] < 0.85 * residuals["matmul"] < 0.85 * residuals["float32"], residuals
    assert counted["cnn"] < 0.75 * counted["matmul"], counted


def test_the_memory_report_compiles_the_bf16_cnn_update(rollout):
    """``eval.perf.profile_iteration --memory-only``'s compile of the whole update (with its optimizer)."""
    from eval.perf.profile_iteration import update_memory

    env = ToyCarryEnv(num_envs=8, num_robots=2)
    memory = update_memory(env, rollout["configs"]["bfloat16"], rollout["nets"]["bfloat16"], fast_jit)
    assert memory["temp_bytes"] > 0 and memory["argument_bytes"] > 0


def test_a_bf16_cnn_policy_loads_acts_and_exports_its_float32_graph(tmp_path):
    import dataclasses

    from algos.policy_file import load_policy
    import eval.export.onnx as export_onnx
    from tests.conftest import write_tiny_policy
    from tests.test_export_onnx import assert_onnx_acts_as_jax, random_observations

    policy = load_policy(write_tiny_policy(tmp_path / "bf16_cnn", cnn_dtype="bfloat16"))
    assert policy.config.network.cnn_dtype == "bfloat16"
    as_float32 = dataclasses.replace(policy.config, network=dataclasses.replace(
        policy.config.network, cnn_dtype="float32", matmul_dtype="float32"))
    policy32 = dataclasses.replace(policy, config=as_float32,
                                   networks=make_networks_from_config(as_float32, 16 * policy.num_robots))
    obs = random_observations(policy, 9)  # a batch assert_onnx_acts_as_jax takes: one float32 program
    scaled_close(np.asarray(policy.actor()(obs)), np.asarray(policy32.actor()(obs)), RTOL)
    import onnx

    path = str(tmp_path / "policy.onnx")
    onnx.save(export_onnx.actor_model(policy), path)
    assert_onnx_acts_as_jax(policy32, path)  # the export is the float32 network


def test_a_bad_cnn_dtype_is_one_error_naming_the_field():
    """(scenarios.train's one line for it: tests/test_config.py.)"""
    for arch in ("per_robot", "set"):
        with pytest.raises(ValueError, match=r"^cnn_dtype must be one of \('float32', 'bfloat16'\), got 'float16'$"):
            make_networks_from_config(PPOConfig.from_flat(policy_arch=arch, cnn_dtype="float16"), 32)


def test_bf16_lax_and_banded_convolutions_are_as_close_to_the_float32_cnn_as_im2cols_with_float32_kernel_gradients():
    """``cnn_dtype="bfloat16"`` with ``conv_impl="xla"`` or ``"xla_per_robot"`` (bf16 ``lax.conv``
    calls, ``low_precision_conv3x3``) or ``"banded"`` (bf16 row matmuls): latents and parameter
    gradients as near the float32 CNN's as the bf16 im2col CNN's are, and float32 kernel
    gradients, not rounded to bf16. (The two bf16 paths round differently: im2col sums the first layer's input
    cotangent from its 9 patch slices in bf16, cuDNN in float32.)"""
    params = _params("per_robot")
    cotangent = np.random.default_rng(4).normal(size=(6, 3, 8)).astype(np.float32)

    def latents_and_grads(conv_impl, cnn_dtype):
        enc = ScanEncoders("per_robot", (4, 8), 8, conv_impl, "float32", cnn_dtype)
        lat, vjp = jax.vjp(lambda p: enc.apply(p, SCANS), params)
        return lat, vjp(cotangent)[0]

    def error(got, want):  # of the largest value
        return float(np.abs(np.asarray(got) - np.asarray(want)).max() / np.abs(np.asarray(want)).max())

    ref_lat, ref_grads = fast_jit(lambda: latents_and_grads("im2col", "float32"))()
    im2col_lat, im2col_grads = fast_jit(lambda: latents_and_grads("im2col", "bfloat16"))()
    for conv_impl, op in (("xla", "conv_general_dilated"), ("xla_per_robot", "conv_general_dilated"),
                          ("banded", "dot_general")):
        enc = ScanEncoders("per_robot", (4, 8), 8, conv_impl, "float32", "bfloat16")
        convs = _ops(enc.apply, params, SCANS, name=op)
        if op == "dot_general":  # the banded kernels are built from the float32 kernel: an einsum
            convs = [c for c in convs if c[0][0] == BF16]
            assert len(convs) == 3, convs  # two banded convs and the latent layer
        assert convs and all(c == ((BF16, BF16), BF16) for c in convs), convs  # bf16 in, bf16 out
        lat, grads = fast_jit(lambda c=conv_impl: latents_and_grads(c, "bfloat16"))()
        assert not np.array_equal(lat, ref_lat) and error(lat, ref_lat) < 1.5 * error(im2col_lat, ref_lat) + 1e-3
        for (path, got), bf16, want in zip(jax.tree_util.tree_flatten_with_path(grads)[0],
                                           jax.tree.leaves(im2col_grads), jax.tree.leaves(ref_grads)):
            assert got.dtype == F32, path
            assert error(got, want) < 1.5 * error(bf16, want) + 1e-3, (path, error(got, want), error(bf16, want))
        kernel = np.asarray(grads["params"]["per_robot"]["Conv3x3_1"]["kernel"])
        assert np.any(kernel != kernel.astype(jnp.bfloat16).astype(np.float32))  # more bits than bf16 has


@pytest.mark.parametrize("stride", [1, 2])
def test_the_bf16_lax_convolution_gradient_is_the_float32_convolutions_on_rounded_operands(stride):
    """``low_precision_conv3x3``'s kernel gradient (its own convolution of ``x`` with the dilated
    cotangent) is the float32 conv's gradient on the same bf16-rounded ``x``, kernel and cotangent."""
    from algos.layers import low_precision_conv3x3

    rng = np.random.default_rng(5)
    x = jnp.asarray(rng.normal(size=(3, 24, 12, 4)), jnp.bfloat16)
    w = jnp.asarray(rng.normal(size=(3, 3, 4, 5)), jnp.float32)
    y, vjp = jax.vjp(lambda x, w: low_precision_conv3x3(x, w, stride), x, w)
    g = jnp.asarray(rng.normal(size=y.shape), jnp.bfloat16)
    dx, dw = vjp(g)
    assert y.dtype == dx.dtype == BF16 and dw.dtype == F32 and dw.shape == w.shape

    def conv32(x, w):
        return jax.lax.conv_general_dilated(x, w, (stride, stride), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))

    w_rounded = w.astype(jnp.bfloat16).astype(F32)
    y32, vjp32 = jax.vjp(conv32, x.astype(F32), w_rounded)
    dx32, dw32 = vjp32(g.astype(F32))
    scaled_close(y.astype(F32), y32, 1e-2)
    scaled_close(dx.astype(F32), dx32, 1e-2)
    np.testing.assert_allclose(dw, dw32, rtol=1e-5, atol=1e-5)  # float32 sums of exact bf16 products
