"""Does a policy get any reward signal? Each Table III term under zero-mean Gaussian actions
of several standard deviations (what PPO's initial ``log_std`` sets), or under a trained
policy's own actions: sampled as in training, and its deterministic mean.

    python -m eval.diagnose.reward_signal --robots 2 --envs 16 --stds 1.0 0.5 0.25 0 --json PATH
    python -m eval.diagnose.reward_signal --policy DIR [--envs 16] [--set PATH=VALUE ...] --json PATH

With ``RewardConfig.only_positive_total`` the per-step total (all terms but termination)
is clipped at zero, so a step whose penalties outweigh its tracking reward teaches nothing
but "do not terminate". ``positive_total_share`` is the share of steps that keep a signal.
At std 1.0 (rsl_rl's default) the leg targets swing by 0.5 rad, the PD torques saturate and
the torque-limit penalty zeroes almost every step; the measurement behind the default std of
0.5 is ``docs/results/recipe/reward_signal_cpu_n2_w16.json``. With ``--policy`` the env is the
policy's training scenario with ``eval.walking``'s settings and the ``--set`` changes, and
``negative_part`` is the mean of what the clip removes, max(-total, 0), per step.
"""

from __future__ import annotations

import argparse

import numpy as np


def gaussian_actions(env, std: float):
    """``act(obs, key)``: zero-mean Gaussian actions of ``std`` for every joint (an untrained policy)."""
    import jax

    return lambda obs, key: std * jax.random.normal(key, (env.num_envs, env.action_dim))


def measure(env, act, steps: int, seed: int) -> dict:
    """The per-step reward terms of ``env`` under ``act(obs, key) -> actions`` for ``steps`` steps."""
    import jax
    import jax.numpy as jnp

    reset, step = jax.jit(env.reset), jax.jit(env.step)
    state, obs = reset(jax.random.PRNGKey(seed))
    key = jax.random.PRNGKey(seed + 1)
    terms, positive, negative, terminated = {}, [], [], []
    for _ in range(steps):
        key, k = jax.random.split(key)
        state, obs, _, term, _, info = step(state, act(obs, k))
        rewards = {n[len("reward/"):]: info[n] for n in info if n.startswith("reward/")}
        for name, value in rewards.items():  # device scalars: read back once, after the loop
            terms.setdefault(name, []).append(jnp.mean(value))
        rest = sum(v for n, v in rewards.items() if n != "termination")
        positive.append(jnp.mean(rest > 0))
        negative.append(jnp.mean(jnp.maximum(-rest, 0.0)))
        terminated.append(jnp.mean(term))
    terms, positive, negative, terminated = jax.device_get((terms, positive, negative, terminated))
    return {"positive_total_share": float(np.mean(positive)), "negative_part": float(np.mean(negative)),
            "terminated_per_step": float(np.mean(terminated)),
            "term_means": {n: float(np.mean(v)) for n, v in sorted(terms.items())}}


def _report(label: str, res: dict) -> None:
    t = res["term_means"]
    print(f"{label}: positive totals {res['positive_total_share']:.3f}, clipped away {res['negative_part']:.4f}/step, "
          f"terminated/step {res['terminated_per_step']:.4f}, torque_limits {t['torque_limits']:.4f}, "
          f"lin_vel_xy {t.get('lin_vel_xy', float('nan')):.4f}", flush=True)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", default=None, help="a trained policy folder: its own actions, sampled and mean")
    p.add_argument("--set", action="append", default=[], metavar="PATH=VALUE", dest="overrides",
                   help="with --policy: override any EnvConfig field (as eval.walking)")
    p.add_argument("--robots", type=int, default=2)
    p.add_argument("--envs", type=int, default=16)
    p.add_argument("--terrain", default="flat")
    p.add_argument("--stds", type=float, nargs="+", default=[1.0, 0.5, 0.25, 0.0])
    p.add_argument("--steps", type=int, default=50, help="control steps per noise level")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default=None)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)

    from eval.provenance import command_line, device_name, versions, write_json
    from newtoncarry.env import TeamCarryEnv
    from newtoncarry.overrides import parse_overrides
    from newtoncarry.scenario import scenario

    runs = []  # (label, act, the row's own fields)
    if args.policy:
        from algos.policy_file import PolicyFileError, load_policy
        from eval.walking import eval_overrides
        from eval.rollout import policy_env

        try:
            policy = load_policy(args.policy)
            env = policy_env(policy, args.envs, args.device, eval_overrides(parse_overrides(args.overrides)))
        except (PolicyFileError, ValueError) as e:
            raise SystemExit(f"eval.diagnose.reward_signal: {e}") from None
        runs = [(f"{mode} actions", policy.actor(deterministic=mode == "mean"), {"actions": mode})
                for mode in ("sampled", "mean")]
        setting = {"policy": args.policy, "robots": env.num_robots, "overrides": parse_overrides(args.overrides)}
    else:
        if args.overrides:
            raise SystemExit("eval.diagnose.reward_signal: --set needs --policy (the untrained team's scenario is fixed)")
        env = TeamCarryEnv(scenario(robots=args.robots, envs=args.envs, terrain=args.terrain, device=args.device))
        runs = [(f"std {std:g}", gaussian_actions(env, std), {"action_std": std}) for std in args.stds]
        setting = {"robots": args.robots, "terrain": args.terrain}
    out = {"command": command_line("eval.diagnose.reward_signal", argv),
           "device": device_name(args.device), "versions": versions(), **setting, "envs": args.envs,
           "only_positive_total": env.cfg.rewards.only_positive_total, "results": []}
    for label, act, fields in runs:
        res = fields | measure(env, act, args.steps, args.seed)
        out["results"].append(res)
        _report(label, res)
        if args.json:
            write_json(args.json, out)
    return out


if __name__ == "__main__":
    main()
