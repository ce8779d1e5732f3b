import flax.linen as nn
import jax
import numpy as np
import pytest

from newtoncarry.mdp.observations import proprio_size
from tests.toy_env import fast_jit
from algos.layers import CONV_SPECS, Conv3x3, banded_conv3x3
from algos.networks import ScanEncoders, make_networks


def _obs(n, batch=3, seed=0):
    # numpy data: eager jax.random would compile a PRNG kernel per shape.
    rng = np.random.default_rng(seed)
    return {
        "proprio": rng.normal(size=(batch, proprio_size(n))).astype(np.float32),
        "height_scan": rng.normal(size=(batch, n, 24, 12)).astype(np.float32),
    }


def _encoder_params(params):
    return params["actor"]["Trunk_0"]["ScanEncoders_0"]


@pytest.mark.parametrize("mode", ["per_robot", "shared"])
@pytest.mark.parametrize("n", [2, 3, 4, 5, 6])
def test_output_shapes_full_size(n, mode):
    # Paper sizes; eval_shape traces init/apply without running the convolutions.
    nets = make_networks(16 * n, mode)
    obs = _obs(n, batch=5)
    params = jax.eval_shape(nets.init, jax.random.PRNGKey(0), obs)
    mean, log_std = jax.eval_shape(nets.actor, params, obs)
    value = jax.eval_shape(nets.critic, params, obs)
    assert mean.shape == (5, 16 * n) and log_std.shape == (16 * n,) and value.shape == (5,)
    enc = _encoder_params(params)
    if mode == "per_robot":
        p = enc["per_robot"]
        assert p["Conv3x3_0"]["kernel"].shape == (n, 3, 3, 1, 16)
        assert p["Conv3x3_1"]["kernel"].shape == (n, 3, 3, 16, 32)
        assert p["Dense_0"]["kernel"].shape == (n, 12 * 6 * 32, 64)
    else:
        p = enc["shared"]
        assert p["Conv3x3_0"]["kernel"].shape == (3, 3, 1, 16)
        assert p["Dense_0"]["kernel"].shape == (12 * 6 * 32, 64)
    # MLP input = proprio + N latents of 64.
    mlp_in = params["critic"]["Trunk_0"]["Dense_0"]["kernel"].shape
    assert mlp_in == (proprio_size(n) + 64 * n, 512)


def test_per_robot_distinct_vs_shared_single_param_set():
    n = 3
    obs = _obs(n)
    per = make_networks(16 * n, "per_robot", hidden_sizes=(16,), latent_dim=8, conv_channels=(4, 8))
    sh = make_networks(16 * n, "shared", hidden_sizes=(16,), latent_dim=8, conv_channels=(4, 8))
    p_per = _encoder_params(fast_jit(per.init)(jax.random.PRNGKey(0), obs))["per_robot"]
    p_sh = _encoder_params(fast_jit(sh.init)(jax.random.PRNGKey(0), obs))["shared"]
    n_per = sum(x.size for x in jax.tree.leaves(p_per))
    n_sh = sum(x.size for x in jax.tree.leaves(p_sh))
    assert n_per == n * n_sh
    k = np.asarray(p_per["Conv3x3_0"]["kernel"])
    for i in range(n):
        for j in range(i + 1, n):
            assert not np.allclose(k[i], k[j])  # independently initialized per robot


def test_encoder_modes_semantics():
    # Same scan for every robot: shared encoder gives identical latents, per-robot ones differ.
    n = 4
    rng = np.random.default_rng(1)
    scan = np.broadcast_to(rng.normal(size=(2, 1, 24, 12)), (2, n, 24, 12)).astype(np.float32)
    for mode, expect_equal in [("shared", True), ("per_robot", False)]:
        enc = ScanEncoders(mode, (4, 8), 8)
        variables = fast_jit(enc.init)(jax.random.PRNGKey(0), scan)
        lat = np.asarray(fast_jit(enc.apply)(variables, scan))
        assert lat.shape == (2, n, 8)
        assert np.allclose(lat[:, 0], lat[:, 1]) == expect_equal
    # Shared mode is permutation-equivariant over robots.
    scans = rng.normal(size=(2, n, 24, 12)).astype(np.float32)
    enc = ScanEncoders("shared", (4, 8), 8)
    apply = fast_jit(enc.apply)
    v = fast_jit(enc.init)(jax.random.PRNGKey(0), scans)
    perm = np.array([2, 0, 3, 1])
    np.testing.assert_allclose(apply(v, scans[:, perm]), np.asarray(apply(v, scans))[:, perm], atol=1e-6)


@pytest.mark.parametrize("stride", [1, 2])
def test_conv_impls_match_flax_conv(stride):
    x = np.random.default_rng(0).normal(size=(2, 24, 12, 3)).astype(np.float32)
    ref = nn.Conv(5, (3, 3), strides=stride, padding="SAME")
    variables = fast_jit(ref.init)(jax.random.PRNGKey(1), x)
    want = fast_jit(ref.apply)(variables, x)
    assert want.shape == ((2, 24, 12, 5) if stride == 1 else (2, 12, 6, 5))
    for impl in ["im2col", "banded", "xla", "xla_per_robot"]:
        got = fast_jit(Conv3x3(5, stride, impl).apply)(variables, x)
        np.testing.assert_allclose(got, want, atol=1e-5)


@pytest.mark.parametrize("form", ["rows", "blocks"])
@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("shape", [(24, 12, 1, 16), (24, 12, 16, 32), (7, 5, 3, 4)])
def test_both_banded_forms_are_lax_conv_with_its_gradients(shape, stride, form):
    """Either form of ``banded_conv3x3``, on the encoder's two layers and on odd sizes (where "SAME"
    pads one side more): ``lax.conv``'s output and input and kernel gradients."""
    h, w, c, f = shape
    rng = np.random.default_rng(stride)
    x, kernel = rng.normal(size=(2, h, w, c)).astype(np.float32), rng.normal(size=(3, 3, c, f)).astype(np.float32)
    cotangent = rng.normal(size=(2, -(-h // stride), -(-w // stride), f)).astype(np.float32)

    def output_and_grads(conv):
        y, vjp = jax.vjp(conv, x, kernel)
        return (y, *vjp(cotangent))

    want = fast_jit(lambda: output_and_grads(
        lambda x, k: jax.lax.conv_general_dilated(x, k, (stride, stride), "SAME", dimension_numbers=CONV_SPECS)))()
    got = fast_jit(lambda: output_and_grads(lambda x, k: banded_conv3x3(x, k, stride, "float32", "float32", form)))()
    for g, w_ in zip(got, want):
        np.testing.assert_allclose(g, w_, atol=1e-4 * np.abs(w_).max())


def test_the_banded_conv_picks_the_form_that_moves_fewer_bytes():
    """The encoder's first layer (one input channel) multiplies row patches, the strided second
    layer row blocks: the default's program is that form's (the blocks form sums shifted
    products, the rows form adds nothing)."""
    rng = np.random.default_rng(0)
    for (c, f, stride), pick in {(1, 16, 1): "rows", (16, 32, 2): "blocks"}.items():
        x, kernel = rng.normal(size=(2, 24, 12, c)).astype(np.float32), rng.normal(size=(3, 3, c, f)).astype(np.float32)
        programs = {form: [e.primitive.name for e in jax.make_jaxpr(
            lambda x, k, form=form: banded_conv3x3(x, k, stride, "float32", "float32", form))(x, kernel).jaxpr.eqns]
            for form in ("rows", "blocks", None)}
        assert ("add" in programs["blocks"]) and ("add" not in programs["rows"])
        assert programs[None] == programs[pick]


def test_robot_by_robot_convolutions_keep_the_parameters_latents_and_gradients_of_im2col():
    """``conv_impl="xla_per_robot"`` (N plain lax.conv calls) initializes the same parameter tree
    and values as the vmapped im2col encoders, and gives their latents and parameter gradients;
    the robots stay apart (robot i's latents move with robot i's kernels only)."""
    n = 3
    scans = np.random.default_rng(2).normal(size=(4, n, 24, 12)).astype(np.float32)
    im2col, per_robot = ScanEncoders("per_robot", (4, 8), 8), ScanEncoders("per_robot", (4, 8), 8, "xla_per_robot")
    params = fast_jit(im2col.init)(jax.random.PRNGKey(0), scans)
    same = fast_jit(per_robot.init)(jax.random.PRNGKey(0), scans)
    assert jax.tree.structure(params) == jax.tree.structure(same)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(same)):
        np.testing.assert_array_equal(a, b)
    cotangent = np.random.default_rng(3).normal(size=(4, n, 8)).astype(np.float32)

    def latents_and_grads(enc, params):
        lat, vjp = jax.vjp(lambda p: enc.apply(p, scans), params)
        return lat, vjp(cotangent)[0]

    want_lat, want_grads = fast_jit(lambda p: latents_and_grads(im2col, p))(params)
    got_lat, got_grads = fast_jit(lambda p: latents_and_grads(per_robot, p))(params)
    assert np.abs(np.asarray(want_lat)).max() > 0.1  # the ReLUs let something through
    np.testing.assert_allclose(got_lat, want_lat, rtol=1e-5, atol=1e-5)
    for a, b in zip(jax.tree.leaves(got_grads), jax.tree.leaves(want_grads)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    bumped = jax.tree.map(lambda p: p.at[1].add(0.5), params)  # robot 1's parameters only
    moved = np.abs(np.asarray(fast_jit(per_robot.apply)(bumped, scans)) - np.asarray(got_lat)).max(axis=(0, 2))
    assert moved[1] > 1e-3 and moved[0] == moved[2] == 0.0


def test_uses_only_proprio_and_scan_and_log_std_init():
    n = 2
    nets = make_networks(32, "per_robot", init_log_std=np.log(0.5), hidden_sizes=(16,), latent_dim=8,
                         conv_channels=(4, 8))
    obs = _obs(n)
    params = fast_jit(nets.init)(jax.random.PRNGKey(0), obs)
    actor, critic = fast_jit(nets.actor), fast_jit(nets.critic)
    mean, log_std = actor(params, obs)
    np.testing.assert_allclose(log_std, np.full(32, np.log(0.5)), rtol=1e-6)
    mean2, _ = actor(params, dict(obs, extra=np.ones((3, 7), np.float32)))
    np.testing.assert_array_equal(mean, mean2)
    v1 = critic(params, obs)
    v2 = critic(params, dict(obs, height_scan=obs["height_scan"] + 1.0))
    assert not np.allclose(v1, v2)  # the scan actually reaches the output
    # Arbitrary leading batch dims ([T, W, ...]) are supported.
    obs_tw = jax.tree.map(lambda x: np.stack([x, x]), obs)
    assert critic(params, obs_tw).shape == (2, 3)


def test_a_critic_on_the_actors_scan_latents_has_no_cnn_and_leaves_the_actor_as_it_is():
    """``critic_scan="actor"``: the actor (parameters and outputs) is the paper's; the critic has
    no CNN of its own, reads the actor's latents (its value moves when they do), and its value
    loss sends no gradient into the actor; one gradient of both counts about half the bytes."""
    import jax.numpy as jnp

    N = 3
    obs = _obs(N, batch=16, seed=4)
    own, on_actor = make_networks(16 * N), make_networks(16 * N, critic_scan="actor")
    p, q = own.init(jax.random.PRNGKey(0), obs), on_actor.init(jax.random.PRNGKey(0), obs)
    assert "ScanEncoders_0" in p["critic"]["Trunk_0"] and "ScanEncoders_0" not in q["critic"]["Trunk_0"]
    assert jax.tree.structure(p["actor"]) == jax.tree.structure(q["actor"])
    np.testing.assert_allclose(on_actor.actor(q, obs)[0], own.actor(q, obs)[0], rtol=1e-6)
    # leading batch dims as the rollout and the evaluation pass them
    assert on_actor.critic(q, {k: x.reshape(4, 4, *x.shape[1:]) for k, x in obs.items()}).shape == (4, 4)
    nudged = jax.tree.map(lambda x: x * 1.5, q["actor"]["Trunk_0"]["ScanEncoders_0"])
    q2 = {**q, "actor": {**q["actor"], "Trunk_0": {**q["actor"]["Trunk_0"], "ScanEncoders_0": nudged}}}
    assert not np.allclose(on_actor.critic(q2, obs), on_actor.critic(q, obs))
    grads = jax.grad(lambda q: on_actor.critic(q, obs).sum())(q)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(grads["actor"]))
    assert any(float(jnp.abs(g).max()) > 0.0 for g in jax.tree.leaves(grads["critic"]))

    def grad_bytes(nets, params):
        loss = lambda params: nets.actor(params, obs)[0].sum() + nets.critic(params, obs).sum()  # noqa: E731
        cost = jax.jit(jax.grad(loss)).lower(params).compile().cost_analysis()
        return (cost[0] if isinstance(cost, list) else cost)["bytes accessed"]

    assert grad_bytes(on_actor, q) < 0.6 * grad_bytes(own, p)
    with pytest.raises(ValueError, match="critic_scan"):
        make_networks(16 * N, critic_scan="mine")


def test_a_shared_scan_encoder_is_trained_by_the_value_loss_and_nothing_else_of_the_actor_is():
    """``critic_scan="shared"``: the critic of ``"actor"`` (same parameters, same value), but the
    value loss's gradient reaches the actor's CNNs, and only them."""
    import jax.numpy as jnp

    N = 2
    obs = _obs(N, batch=8, seed=5)
    on_actor, shared = make_networks(16 * N, critic_scan="actor"), make_networks(16 * N, critic_scan="shared")
    q = on_actor.init(jax.random.PRNGKey(0), obs)
    assert jax.tree.structure(shared.init(jax.random.PRNGKey(0), obs)) == jax.tree.structure(q)
    np.testing.assert_array_equal(shared.critic(q, obs), on_actor.critic(q, obs))
    grads = jax.grad(lambda q: shared.critic(q, obs).sum())(q)["actor"]
    encoder = grads["Trunk_0"].pop("ScanEncoders_0")
    assert all(float(jnp.abs(g).max()) > 0.0 for g in jax.tree.leaves(encoder))
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(grads))  # the actor's MLP and head


@pytest.mark.parametrize("critic_scan", ["own", "actor", "shared"])
def test_actor_and_critic_in_one_pass_is_the_two_calls_with_their_gradient(critic_scan):
    """The loss's ``actor_and_critic``: the actor's and the critic's outputs and the gradient of any
    function of both, as the two separate calls give them; for a ``"shared"`` encoder one backward
    pass through it, not two (XLA merges the repeated forward, not the two backward passes)."""
    N = 2
    obs = _obs(N, batch=8, seed=6)
    nets = make_networks(16 * N, hidden_sizes=(16,), latent_dim=8, conv_channels=(4, 8), critic_scan=critic_scan)
    params = fast_jit(nets.init)(jax.random.PRNGKey(1), obs)
    weights = np.random.default_rng(0).normal(size=(8, 16 * N)).astype(np.float32)

    def objective(heads):
        def of(p):
            mean, log_std, value = heads(p)  # once: two calls would be two encoder passes again
            return (mean * weights).sum() + (value ** 2).sum() + log_std.sum()
        return of

    def separate(p):
        return (*nets.actor(p, obs), nets.critic(p, obs))

    joint = fast_jit(lambda p: nets.actor_and_critic(p, obs))(params)
    for a, b in zip(joint, fast_jit(separate)(params)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    g_joint = fast_jit(jax.grad(objective(lambda p: nets.actor_and_critic(p, obs))))(params)
    g_separate = fast_jit(jax.grad(objective(separate)))(params)
    for a, b in zip(jax.tree.leaves(g_joint), jax.tree.leaves(g_separate)):
        np.testing.assert_allclose(a, b, rtol=2e-4, atol=1e-6)

    def flops(heads):
        cost = jax.jit(jax.grad(objective(heads))).lower(params).compile().cost_analysis()
        return (cost[0] if isinstance(cost, list) else cost)["flops"]

    if critic_scan == "shared":  # about the critic_scan="actor" gradient's count
        assert flops(lambda p: nets.actor_and_critic(p, obs)) < 0.8 * flops(separate)
    else:
        assert flops(lambda p: nets.actor_and_critic(p, obs)) == flops(separate)
