"""Learning half of newtoncarry: centralized PPO for a team of quadrupeds.

Modules (functional JAX in the PureJaxRL / Brax style: explicit state pytrees,
pure functions, everything hot runs under ``jax.jit``):

- ``networks``:   actor-critic (per-robot height-scan CNN encoders + MLP), Flax linen.
- ``set_networks``: team-size-agnostic set / decentralized actor-critics (a token per robot).
- ``losses``:     GAE, PPO clipped surrogate / clipped value loss, Gaussian helpers.
- ``normalizer``: running mean/variance observation normalizer (Chan/Welford), psum-exact.
- ``ppo``:        ``PPOConfig``, ``TrainState``, rollout and update builders, adaptive LR,
                  multi-device data parallel update via ``jax.shard_map``.
- ``checkpoint``: atomic msgpack checkpoints.
- ``runner``:     host training loop (one jitted rollout + one jitted update per iteration).

Submodules are imported lazily by the caller (``from algos import ppo``) so that importing
``algos`` alone stays cheap.
"""
