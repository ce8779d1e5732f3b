import math

import jax
import jax.numpy as jnp
import numpy as np

from algos import losses


def _gae_loop(r, v, nv, term, trunc, gamma, lam):
    T, B = r.shape
    adv = np.zeros((T, B))
    for b in range(B):
        running = 0.0
        for t in reversed(range(T)):
            delta = r[t, b] + gamma * (0.0 if term[t, b] else nv[t, b]) - v[t, b]
            done = term[t, b] or trunc[t, b]
            running = delta + gamma * lam * (0.0 if done else running)
            adv[t, b] = running
    return adv, adv + v


def test_gae_matches_python_loop():
    rng = np.random.default_rng(0)
    T, B = 9, 6
    r = rng.normal(size=(T, B)).astype(np.float32)
    v = rng.normal(size=(T, B)).astype(np.float32)
    nv = rng.normal(size=(T, B)).astype(np.float32)
    term = rng.random((T, B)) < 0.15
    trunc = (rng.random((T, B)) < 0.15) & ~term
    trunc[2, 0] = term[2, 0] = True  # both flags at once: termination wins (no bootstrap)
    assert term.any() and trunc.any()
    adv, ret = jax.jit(losses.compute_gae, static_argnums=(5, 6))(r, v, nv, term, trunc, 0.99, 0.95)
    adv_ref, ret_ref = _gae_loop(r, v, nv, term, trunc, 0.99, 0.95)
    np.testing.assert_allclose(adv, adv_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, ret_ref, rtol=1e-5, atol=1e-5)


def test_gae_timeout_bootstraps_final_value():
    # One step, truncated: A = r + γ V(final_obs) - V; terminated: A = r - V.
    r, v, nv = jnp.array([[1.0, 1.0]]), jnp.array([[0.5, 0.5]]), jnp.array([[2.0, 2.0]])
    adv, _ = losses.compute_gae(r, v, nv, jnp.array([[False, True]]), jnp.array([[True, False]]), 0.9, 0.95)
    np.testing.assert_allclose(adv, [[1.0 + 0.9 * 2.0 - 0.5, 1.0 - 0.5]], rtol=1e-6)


def test_clipped_policy_loss_by_hand():
    # ratios e^{logp - old} = [1.5, 0.5, 1.1, 0.7]; ε = 0.2
    logp = jnp.log(jnp.array([1.5, 0.5, 1.1, 0.7]))
    old = jnp.zeros(4)
    adv = jnp.array([2.0, 1.0, -1.0, -3.0])
    # per sample max(-A ρ, -A clip(ρ)):
    #   A=2, ρ=1.5: max(-3, -2.4) = -2.4      A=1, ρ=0.5: max(-0.5, -0.8) = -0.5
    #   A=-1, ρ=1.1: max(1.1, 1.1) = 1.1      A=-3, ρ=0.7: max(2.1, 2.4) = 2.4
    loss, clip_frac = losses.clipped_policy_loss(logp, old, adv, 0.2)
    np.testing.assert_allclose(loss, (-2.4 - 0.5 + 1.1 + 2.4) / 4, rtol=1e-6)
    np.testing.assert_allclose(clip_frac, 3 / 4)


def test_clipped_policy_loss_one_ratio_per_factor():
    # Two samples, two robots each: ratios [[1.5, 1.0], [1.0, 0.9]], A = [1, -1], ε = 0.2.
    logp = jnp.log(jnp.array([[1.5, 1.0], [1.0, 0.9]]))
    adv = jnp.array([1.0, -1.0])
    loss, clip_frac = losses.clipped_policy_loss(logp, jnp.zeros((2, 2)), adv, 0.2)
    # Each robot's ratio clipped alone: max(-1.5, -1.2) = -1.2, -1, 1, max(0.9, 0.9) = 0.9.
    np.testing.assert_allclose(loss, (-1.2 - 1.0 + 1.0 + 0.9) / 4, rtol=1e-6)
    np.testing.assert_allclose(clip_frac, 1 / 4)
    # The team's ratios (1.5, 0.9) give another loss: only the first sample is clipped.
    team, _ = losses.clipped_policy_loss(logp.sum(-1), jnp.zeros(2), adv, 0.2)
    np.testing.assert_allclose(team, (-1.2 + 0.9) / 2, rtol=1e-6)


def test_clipped_value_loss_by_hand():
    values = jnp.array([1.0, 0.0, 2.0])
    old = jnp.array([0.5, 0.0, 1.0])
    returns = jnp.array([0.0, 1.0, 1.0])
    # clipped values: 0.5+clip(0.5)=0.7, 0.0, 1.0+clip(1.0)=1.2
    # max((v-R)^2, (vc-R)^2): max(1, 0.49)=1, max(1, 1)=1, max(1, 0.04)=1
    np.testing.assert_allclose(losses.clipped_value_loss(values, old, returns, 0.2), 1.0, rtol=1e-6)
    # A case where the clipped error is the larger one: V moved past R but V_clip stays short.
    v, o, R = jnp.array([1.1]), jnp.array([0.0]), jnp.array([1.0])
    np.testing.assert_allclose(losses.clipped_value_loss(v, o, R, 0.2), (0.2 - 1.0) ** 2, rtol=1e-6)


def test_gaussian_log_prob_entropy_kl():
    x, mean, log_std = jnp.array([[0.3, -1.0]]), jnp.array([[0.0, 1.0]]), jnp.log(jnp.array([[1.0, 2.0]]))
    ref = sum(-0.5 * ((xi - m) / s) ** 2 - math.log(s) - 0.5 * math.log(2 * math.pi)
              for xi, m, s in [(0.3, 0.0, 1.0), (-1.0, 1.0, 2.0)])
    np.testing.assert_allclose(losses.gaussian_log_prob(x, mean, log_std), [ref], rtol=1e-6)
    np.testing.assert_allclose(
        losses.gaussian_entropy(log_std), [2 * (0.5 + 0.5 * math.log(2 * math.pi)) + math.log(2.0)], rtol=1e-6
    )
    # KL(N(0,1) || N(1,2)) = log 2 + (1 + 1) / 8 - 1/2
    kl = losses.gaussian_kl(jnp.array([0.0]), jnp.array([0.0]), jnp.array([1.0]), jnp.log(jnp.array([2.0])))
    np.testing.assert_allclose(kl, math.log(2.0) + 0.25 - 0.5, rtol=1e-6)
    assert float(losses.gaussian_kl(mean, log_std, mean, log_std)[0]) == 0.0
    # Monte Carlo check of the direction: E_old[log p_old - log p_new].
    mo, so = jnp.array([0.2, -0.4]), jnp.array([0.1, -0.3])  # old mean, log std
    mn, sn = jnp.array([0.5, 0.0]), jnp.array([-0.2, 0.1])  # new mean, log std
    s = mo + jnp.exp(so) * np.random.default_rng(0).normal(size=(200_000, 2)).astype(np.float32)
    mc = jnp.mean(losses.gaussian_log_prob(s, mo, so) - losses.gaussian_log_prob(s, mn, sn))
    np.testing.assert_allclose(losses.gaussian_kl(mo, so, mn, sn), mc, atol=1e-2)


def test_normalize_advantages():
    a = jnp.array([1.0, 2.0, 3.0, 6.0])
    n = losses.normalize_advantages(a)
    np.testing.assert_allclose(n, (a - 3.0) / (np.sqrt(3.5) + 1e-8), rtol=1e-6)
