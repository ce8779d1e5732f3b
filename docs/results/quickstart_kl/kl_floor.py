"""KL(behaviour || current) with the parameters the rollout used: should be ~0 (numerics only)."""
import sys, json
import jax, jax.numpy as jnp, numpy as np
from algos import ppo
from algos.ppo_config import resolve_ppo_config, make_networks_from_config
from newtoncarry.env import TeamCarryEnv
from newtoncarry.scenario import scenario

W = 32
out = {}
for label, ov in (("defaults", {}), ("float32", {"network.matmul_dtype": "float32", "network.cnn_dtype": "float32",
                                                 "network.conv_impl": "im2col"})):
    config = resolve_ppo_config(W, "per_robot", ov)
    env = TeamCarryEnv(scenario(robots=2, terrain="flat", envs=W, device="cpu"))
    networks = make_networks_from_config(config, env.action_dim)
    state, obs = jax.jit(env.reset)(jax.random.PRNGKey(0))
    ts = ppo.init_train_state(jax.random.PRNGKey(1), config, networks, obs)
    rollout = jax.jit(ppo.make_rollout(env, config, networks))
    for it in range(2):
        ts, state, obs, batch, metrics = rollout(ts, state, obs)
        samples = ppo.gae_samples(config, batch)
        loss = ppo.make_loss(config, networks)
        flat = jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), samples)
        _, aux = jax.jit(loss)(ts.params, ts.normalizer, flat, flat.advantage)
        # and after the normalizer update the runner does at the end of an update
        from algos.normalizer import update_normalizer
        norm2 = update_normalizer(ts.normalizer, batch.obs, None)
        _, aux2 = jax.jit(loss)(ts.params, norm2, flat, flat.advantage)
        out[f"{label} it{it}"] = (float(aux["kl"]), float(aux2["kl"]))
        print(label, it, "kl same params, same normalizer:", float(aux["kl"]), " after normalizer update:", float(aux2["kl"]), flush=True)
        ts = ts.replace(normalizer=norm2) if hasattr(ts, "replace") else ts._replace(normalizer=norm2)
json.dump(out, open("/tmp/wk/kl/kl.json", "w"), indent=1)
