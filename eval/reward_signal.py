"""Does an untrained policy get any reward signal? Each Table III term under zero-mean
Gaussian actions of several standard deviations (what PPO's initial ``log_std`` sets).

    python -m eval.reward_signal --robots 2 --envs 16 --stds 1.0 0.5 0.25 0 --json PATH

With ``RewardConfig.only_positive_total`` the per-step total (all terms but termination)
is clipped at zero, so a step whose penalties outweigh its tracking reward teaches nothing
but "do not terminate". ``positive_total_share`` is the share of steps that keep a signal.
At std 1.0 (rsl_rl's default) the leg targets swing by 0.5 rad, the PD torques saturate and
the torque-limit penalty zeroes almost every step; the measurement behind the default std of
0.5 is ``eval/results/recipe/reward_signal_cpu_n2_w16.json``.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def measure(env, std: float, steps: int, seed: int) -> dict:
    import jax
    import jax.numpy as jnp

    reset, step = jax.jit(env.reset), jax.jit(env.step)
    state, _ = reset(jax.random.PRNGKey(seed))
    key = jax.random.PRNGKey(seed + 1)
    terms, positive, terminated = {}, [], []
    for _ in range(steps):
        key, k = jax.random.split(key)
        state, _, _, term, _, info = step(state, std * jax.random.normal(k, (env.num_envs, env.action_dim)))
        rewards = {n[len("reward/"):]: info[n] for n in info if n.startswith("reward/")}
        for name, value in rewards.items():  # device scalars: read back once, after the loop
            terms.setdefault(name, []).append(jnp.mean(value))
        rest = sum(v for n, v in rewards.items() if n != "termination")
        positive.append(jnp.mean(rest > 0))
        terminated.append(jnp.mean(term))
    terms, positive, terminated = jax.device_get((terms, positive, terminated))
    return {"action_std": std, "positive_total_share": float(np.mean(positive)),
            "terminated_per_step": float(np.mean(terminated)),
            "term_means": {n: float(np.mean(v)) for n, v in sorted(terms.items())}}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", type=int, default=2)
    p.add_argument("--envs", type=int, default=16)
    p.add_argument("--terrain", default="flat")
    p.add_argument("--stds", type=float, nargs="+", default=[1.0, 0.5, 0.25, 0.0])
    p.add_argument("--steps", type=int, default=50, help="control steps per noise level")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default=None)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)

    from eval.bench import device_name, versions, write_json
    from newtoncarry.env import TeamCarryEnv
    from scenarios.teams import scenario

    env = TeamCarryEnv(scenario(robots=args.robots, envs=args.envs, terrain=args.terrain, device=args.device))
    out = {"command": "python -m eval.reward_signal " + " ".join(sys.argv[1:] if argv is None else argv),
           "device": device_name(args.device), "versions": versions(), "robots": args.robots, "envs": args.envs,
           "terrain": args.terrain, "only_positive_total": env.cfg.rewards.only_positive_total, "results": []}
    for std in args.stds:
        res = measure(env, std, args.steps, args.seed)
        out["results"].append(res)
        t = res["term_means"]
        print(f"std {std:g}: positive totals {res['positive_total_share']:.3f}, terminated/step "
              f"{res['terminated_per_step']:.4f}, torque_limits {t['torque_limits']:.4f}, "
              f"lin_vel_xy {t.get('lin_vel_xy', float('nan')):.4f}", flush=True)
        if args.json:
            write_json(args.json, out)
    return out


if __name__ == "__main__":
    main()
