"""Fig. 5 style: the payload's velocity against the command over time, from ``eval.suite``'s
``tracking.json`` (its first counted world, 10 Hz), with roll/pitch rates, tilt and hinge gap.

    python -m paper_figs.tracking docs/results/suite/tracking.json --out paper_figs/out
"""

from __future__ import annotations

import os

from paper_figs.results_file import live_series, read_results, save_figure


def plot_tracking(result: dict, path: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = live_series(result["series"])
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
    ended = [x for x, ok in zip(t, s["live"]) if not ok]
    note = f", first episode ended at {ended[0]:.1f} s" if ended else ""
    policy = f"{result['policy']}: " if result.get("policy") else ""
    fig.suptitle(f"{policy}payload velocity tracking (world {s['world']}{note})", fontsize=10)
    return save_figure(fig, path)


def main(argv=None) -> str:
    results, out = read_results(argv, __doc__, "tracking.json")
    path = plot_tracking(results, os.path.join(out, "fig5_tracking.png"))
    print(f"wrote {path}")
    return path


if __name__ == "__main__":
    main()
