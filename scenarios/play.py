"""Roll a trained policy out deterministically and write its per-step record as CSV, or steer it live in a browser.

    python -m scenarios.play --policy policies/n2_flat [--robots N] [--command VX VY WZ] [--seconds S]
        [--worlds W] [--set PATH=VALUE ...] [--out play.csv] [--seed 0] [--device cpu]
    python -m scenarios.play --policy policies/set_mixed --robots 4 --viewer [--viewer-host H --viewer-port P]

The environment is the one the policy was trained on (its ``policy.json``), with ``--set``
overrides on top (payload mass, friction, terrain, pushes: any ``EnvConfig`` field).
``--robots N`` plays another team size: any N in 2..6 for a set or decentralized policy (a
mixed-size run's policy plays its smallest trained size by default); a per_robot policy
refuses any N but its own with one line. Without ``--command`` the env samples commands as
in training. Columns: step, time, world, commanded V*lx, V*ly, w*lz, payload Vlx, Vly, Vlz,
wlx, wly, wlz (payload frame), net arm force on the payload Fx, Fy, Fz (world frame),
tracking score, done. ``eval.walking`` builds on ``eval.rollout``.

``--viewer`` serves a page (``eval.viewer``, viser) with the team live, sliders for the
command, buttons to push the payload and reset, until Ctrl-C. The page steers the
simulation, so it listens on 127.0.0.1 unless ``--viewer-host`` says otherwise.
"""

from __future__ import annotations

import argparse
import csv
import sys

COLUMNS = ["step", "time", "world", "cmd_vx", "cmd_vy", "cmd_wz", "vx", "vy", "vz", "wx", "wy", "wz",
           "force_x", "force_y", "force_z", "tracking", "done"]


def main(argv=None):
    from eval.cli import Defaults, add_policy_flags, open_policy_env, parse, wrote

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_policy_flags(p, Defaults(worlds=(1, 1), seconds=(30.0, 10.0), out="play.csv", out_help="CSV file to write"))
    p.add_argument("--viewer", action="store_true", help="steer the team live in a browser page instead")
    p.add_argument("--viewer-host", default="127.0.0.1", help="address the page listens on (default: 127.0.0.1)")
    p.add_argument("--viewer-port", type=int, default=8080, help="its port (default: 8080)")
    args = parse(p, "play", argv)
    if args.viewer:
        return serve_viewer(args)

    import numpy as np

    from algos.policy_file import PolicyFileError
    from eval.rollout import control_steps, rollout

    policy, env = open_policy_env(args)
    try:
        steps = control_steps(args.seconds, env.dt)
    except ValueError as e:
        raise SystemExit(f"play: {e}") from None
    command = None if args.command is None else list(args.command)
    with open(args.out, "w", newline="") as f:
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
    wrote(f"{args.out} ({steps} steps x {args.worlds} worlds)")
    return args.out


def serve_viewer(args):
    """Serve ``eval.viewer``'s page until Ctrl-C."""
    from algos.policy_file import PolicyFileError
    from eval import viewer
    from eval.cli import open_policy
    from newtoncarry.overrides import parse_overrides

    policy = open_policy(args)
    try:
        env = viewer.live_env(policy, args.device, parse_overrides(args.overrides), robots=args.robots)
        server, loop = viewer.start(policy, env, args.viewer_host, args.viewer_port, args.seed)
    except (PolicyFileError, ValueError, OSError, ImportError) as e:  # OSError: the port is taken
        raise SystemExit(f"play: {e}") from None
    if args.command is not None:
        for slider, value in zip(loop.controls.sliders, args.command):
            slider.value = value
    print(f"viewer: {viewer.url(server)} ({env.num_robots} robots; Ctrl-C stops)", file=sys.stderr)
    print(viewer.ARMS_NOTE, file=sys.stderr)
    try:
        loop.run()
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop(server)
    rate = loop.mean_steps_per_s()
    print(f"viewer: stopped after {loop.steps} steps; the simulation ran at {rate:.0f} steps/s, {rate * env.dt:.2f}x "
          f"real time ({1 / env.dt:.0f} steps/s)", file=sys.stderr)


if __name__ == "__main__":
    main()
