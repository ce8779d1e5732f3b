"""Figs. 7/8 style: each push of ``eval.suite``'s ``disturbance.json``: the payload's velocity
against the command and the net arm force on the payload over time (first counted world, 10 Hz).

    python -m paper_figs.disturbance docs/results/suite/disturbance.json --out paper_figs/out
"""

from __future__ import annotations

import os

from paper_figs.results_file import draw_from_results, live_series, save_figure


def plot_push(run: dict, path: str, policy: str = "") -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = live_series(run["series"])
    t = s["t_s"]
    fig, (vel, force) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for v, cmd, color in (("vx", "cmd_vx", "tab:blue"), ("vy", "cmd_vy", "tab:orange"), ("vz", None, "tab:green")):
        vel.plot(t, s[v], color=color, label=f"payload {v}")
        if cmd:
            vel.plot(t, s[cmd], "--", color=color, lw=1, label=cmd)
    vel.set(ylabel="velocity [m/s]")
    for k in ("force_x", "force_y", "force_z", "force_norm"):
        force.plot(t, s[k], lw=1.5 if k == "force_norm" else 1, label=k)
    force.set(xlabel="time [s]", ylabel="net arm force on payload [N]")
    for ax in (vel, force):
        ax.axvline(run["push_at_s"], color="red", ls=":", lw=1)
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    push = ", ".join(f"{v:.2f}" for v in run["push_velocity_mps"])
    fig.suptitle(f"{policy + ': ' if policy else ''}{run['name']}: push ({push}) m/s at {run['push_at_s']:.1f} s",
                 fontsize=10)
    return save_figure(fig, path)


def plot_pushes(results: dict, out_dir: str) -> list[str]:
    return [plot_push(r, os.path.join(out_dir, f"fig7_8_{r['name']}.png"), results.get("policy", ""))
            for r in results["runs"]]


def main(argv=None) -> list[str]:
    return draw_from_results(argv, __doc__, "disturbance.json", plot_pushes)


if __name__ == "__main__":
    main()
