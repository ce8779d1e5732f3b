"""Records every array an env returns over a short run, or compares two recordings bit for bit:
a refactor that only moves code must leave ``reset`` and ``step`` unchanged.

    python -m eval.diagnose.env_golden record OUT.npz      # on the reference code
    python -m eval.diagnose.env_golden compare A.npz B.npz # every array np.array_equal

The run: rough terrain, 4 worlds, N = 2 and N = 3, reset with key 0, then 40 control steps of
fixed pseudo-random actions (numpy seed 0) with 0.3 s episodes, so every world resets midway.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

STEPS = 40
TEAM_SIZES = (2, 3)


def flatten(prefix: str, tree) -> dict[str, np.ndarray]:
    """``{prefix/<leaf path>: array}`` for every leaf of ``tree``."""
    import jax

    return {f"{prefix}{jax.tree_util.keystr(path)}": np.asarray(leaf)
            for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}


def run(robots: int) -> dict[str, np.ndarray]:
    import jax
    import jax.numpy as jnp

    from newtoncarry.env import TeamCarryEnv
    from newtoncarry.scenario import scenario

    env = TeamCarryEnv(scenario(robots=robots, terrain="rough", envs=4, device="cpu", terrain_levels=2,
                                overrides={"episode_length": "0.3"}))
    rng = np.random.default_rng(0)
    state, obs = env.reset(jax.random.PRNGKey(0))
    out = flatten(f"n{robots}/reset/state", state) | flatten(f"n{robots}/reset/obs", obs)
    step = jax.jit(env.step)
    done = 0
    for i in range(STEPS):
        action = jnp.asarray(0.5 * rng.standard_normal((env.num_envs, env.action_dim)), jnp.float32)
        state, obs, reward, terminated, truncated, info = step(state, action)
        parts = dict(state=state, obs=obs, reward=reward, terminated=terminated, truncated=truncated, info=info)
        for name, part in parts.items():
            out |= flatten(f"n{robots}/{i}/{name}", part)
        done += int(np.sum(np.asarray(info["done"])))
    if done < 4:
        raise SystemExit(f"N = {robots}: only {done} resets; the run must cover the auto-reset")
    return out


def compare(a_path: str, b_path: str) -> int:
    a, b = np.load(a_path), np.load(b_path)
    missing = sorted(set(a.files) ^ set(b.files))
    changed = [k for k in sorted(set(a.files) & set(b.files)) if not np.array_equal(a[k], b[k], equal_nan=True)
               or a[k].dtype != b[k].dtype]
    print(f"{len(a.files)} vs {len(b.files)} arrays; {len(missing)} in one only; {len(changed)} differ")
    for k in (missing + changed)[:20]:
        print("  ", k)
    return 1 if missing or changed else 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    rec = sub.add_parser("record")
    rec.add_argument("out")
    cmp_ = sub.add_parser("compare")
    cmp_.add_argument("a")
    cmp_.add_argument("b")
    args = p.parse_args(argv)
    if args.cmd == "compare":
        return compare(args.a, args.b)
    arrays = {}
    for n in TEAM_SIZES:
        arrays |= run(n)
    np.savez_compressed(args.out, **arrays)
    print(f"wrote {len(arrays)} arrays to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
