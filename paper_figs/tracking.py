"""Fig. 5 style: the payload's velocity against the command over time, from ``eval.suite``'s
``tracking.json`` (its first counted world, 10 Hz), with roll/pitch rates, tilt and hinge gap.

    python -m paper_figs.tracking eval/results/suite/tracking.json --out paper_figs/out
"""

from __future__ import annotations

import argparse
import json
import os


def plot_tracking(result: dict, path: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = result["series"]
    t = s["t_s"]
    fig, axes = plt.subplots(3, 1, figsize=(8, 7.5), sharex=True)
    for ax, (v, cmd, name) in zip(axes[:2], (("vx", "cmd_vx", "V_x"), ("vy", "cmd_vy", "V_y"))):
        ax.plot(t, s[v], label=f"payload {name}")
        ax.plot(t, s[cmd], "k--", lw=1, label="command")
        ax.set(ylabel=f"{name} [m/s]")
        ax.legend(loc="upper right", fontsize=8)
    ax = axes[2]
    ax.plot(t, s["wx"], lw=1, label="w_x [rad/s]")
    ax.plot(t, s["wy"], lw=1, label="w_y [rad/s]")
    ax.plot(t, [h * 100 for h in s["hinge_error_m"]], lw=1, label="max hinge gap [cm]")
    ax.plot(t, s["tilt_deg"], lw=1, label="payload tilt [deg]")
    ax.set(xlabel="time [s]")
    ax.legend(loc="upper right", fontsize=8)
    for p in result["phases"][1:]:
        for a in axes:
            a.axvline(p["start_s"], color="gray", ls=":", lw=1)
    for a in axes:
        a.grid(alpha=0.3)
    fig.suptitle(f"payload velocity tracking (world {s['world']})", fontsize=10)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None) -> str:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("results", help="tracking.json of eval.suite")
    p.add_argument("--out", default="paper_figs/out")
    args = p.parse_args(argv)
    with open(args.results) as f:
        path = plot_tracking(json.load(f), os.path.join(args.out, "fig5_tracking.png"))
    print(f"wrote {path}")
    return path


if __name__ == "__main__":
    main()
