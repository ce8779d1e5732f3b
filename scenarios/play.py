"""Roll a trained policy out deterministically and write its per-step record as CSV.

    python -m scenarios.play --checkpoint RUN_DIR [--steps 1500] [--csv play.csv] [--envs 1]

Columns: step, time, world, commanded V*lx, V*ly, w*lz, payload Vlx, Vly, Vlz, wlx, wly,
wlz (payload frame), net arm force on the payload Fx, Fy, Fz (world frame), tracking
reward. The evaluation suite builds on this file.
"""

from __future__ import annotations

import argparse
import csv
import os

COLUMNS = ["step", "time", "world", "cmd_vx", "cmd_vy", "cmd_wz", "vx", "vy", "vz", "wx", "wy", "wz",
           "force_x", "force_y", "force_z", "tracking"]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="run folder (or a checkpoint file inside it)")
    p.add_argument("--steps", type=int, default=1500, help="control steps (1500 = 30 s)")
    p.add_argument("--envs", type=int, default=1)
    p.add_argument("--csv", default=None, help="output CSV (default: RUN_DIR/play.csv)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    import jax
    import numpy as np

    from algos import checkpoint as ckpt
    from algos.runner import load_policy
    from newtoncarry.env import TeamCarryEnv

    from .teams import load_scenario

    run_dir = args.checkpoint if os.path.isdir(args.checkpoint) else os.path.dirname(os.path.dirname(args.checkpoint))
    path = args.checkpoint if os.path.isfile(args.checkpoint) else ckpt.latest_checkpoint(os.path.join(run_dir, "checkpoints"))
    _, cfg = load_scenario(run_dir, envs=args.envs)
    env = TeamCarryEnv(cfg)
    state, obs = jax.jit(env.reset)(jax.random.PRNGKey(args.seed))
    act, _, _ = load_policy(path, obs, deterministic=True)
    step = jax.jit(env.step)
    out = args.csv or os.path.join(run_dir, "play.csv")
    with open(out, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(COLUMNS)
        for t in range(args.steps):
            state, obs_next, reward, terminated, truncated, info = step(state, act(obs))
            rows = np.concatenate([np.asarray(info["command"]), np.asarray(info["payload_lin_vel"]),
                                   np.asarray(info["payload_ang_vel"]), np.asarray(info["payload_force"]),
                                   np.asarray(info["tracking"])[:, None]], axis=1)
            for w, row in enumerate(rows):
                writer.writerow([t, f"{(t + 1) * env.dt:.3f}", w, *[f"{v:.5f}" for v in row]])
            obs = obs_next
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    main()
