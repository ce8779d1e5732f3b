"""Roll a trained policy out deterministically and write its per-step record as CSV.

    python -m scenarios.play --policy policies/n2_flat [--robots N] [--command VX VY WZ] [--seconds 30]
        [--envs 1] [--set PATH=VALUE ...] [--csv play.csv] [--seed 0] [--device cpu]

The environment is the one the policy was trained on (its ``policy.json``), with ``--set``
overrides on top (payload mass, friction, terrain, pushes: any ``EnvConfig`` field).
``--robots N`` plays another team size: any N in 2..6 for a set or decentralized policy (a
mixed-size run's policy plays its smallest trained size by default); a per_robot policy
refuses any N but its own with one line. Without
``--command`` the env samples commands as in training. Columns: step, time, world, commanded
V*lx, V*ly, w*lz, payload Vlx, Vly, Vlz, wlx, wly, wlz (payload frame), net arm force on the
payload Fx, Fy, Fz (world frame), tracking score, done. ``eval.walking`` builds on
``eval.rollout``.
"""

from __future__ import annotations

import argparse
import csv
import sys

COLUMNS = ["step", "time", "world", "cmd_vx", "cmd_vy", "cmd_wz", "vx", "vy", "vz", "wx", "wy", "wz",
           "force_x", "force_y", "force_z", "tracking", "done"]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", required=True, help="policy folder (policies/<name>, or a run's policy/)")
    p.add_argument("--command", type=float, nargs=3, default=None, metavar=("VX", "VY", "WZ"),
                   help="fixed payload command [m/s, m/s, rad/s] in the payload frame")
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--envs", type=int, default=1)
    p.add_argument("--robots", type=int, default=None, metavar="N",
                   help="team size (default: the policy's); any N in 2..6 for a set or decentralized policy")
    p.add_argument("--set", action="append", default=[], metavar="PATH=VALUE", dest="overrides",
                   help="override any EnvConfig field, e.g. --set model.team.payload_mass=30")
    p.add_argument("--csv", default="play.csv")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default=None, help="Warp device (cpu, cuda:0)")
    args = p.parse_args(argv)

    import numpy as np

    from algos.policy_file import PolicyFileError, load_policy
    from eval.rollout import control_steps, policy_env, rollout

    from newtoncarry.overrides import parse_overrides

    try:
        policy = load_policy(args.policy)
        team = {} if args.robots is None else {"robots": args.robots}
        env = policy_env(policy, args.envs, args.device, parse_overrides(args.overrides), **team)
        steps = control_steps(args.seconds, env.dt)
    except (PolicyFileError, ValueError) as e:
        raise SystemExit(f"play: {e}") from None
    command = None if args.command is None else list(args.command)
    with open(args.csv, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(COLUMNS)

        def write(t, info, terminated, truncated):
            rows = np.concatenate([np.asarray(info["command"]), np.asarray(info["payload_lin_vel"]),
                                   np.asarray(info["payload_ang_vel"]), np.asarray(info["payload_force"]),
                                   np.asarray(info["tracking"])[:, None], np.asarray(info["done"])[:, None]], axis=1)
            for w, row in enumerate(rows):
                writer.writerow([t, f"{(t + 1) * env.dt:.3f}", w, *[f"{v:.5f}" for v in row[:-1]], int(row[-1])])

        try:
            rollout(policy, env, steps, (lambda t: command) if command else None, args.seed, write)
        except PolicyFileError as e:
            raise SystemExit(f"play: {e}") from None
    print(f"wrote {args.csv}: {steps} steps x {args.envs} worlds", file=sys.stderr)
    return args.csv


if __name__ == "__main__":
    main()
