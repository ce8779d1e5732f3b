"""Sweep the benchmark over team sizes and world counts, then plot it.

    python -m eval.sweep --robots 2 4 6 --worlds 512 2048 8192 --out eval/results [--sections physics,mujoco_warp]

Each point runs ``eval.bench`` in its own process (so that GPU memory and compiled
graphs of one point cannot affect the next) and writes ``bench_n{N}_w{W}.json``; the
plot ``sweep.png`` shows world-steps/s of each section against W, one line per N.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import subprocess
import sys


def plot(out_dir: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    runs = [json.load(open(p)) for p in sorted(glob.glob(os.path.join(out_dir, "bench_n*_w*.json")))]
    sections = [s for s in ("physics", "mujoco_warp", "mjx") if any("world_steps_per_s" in r.get(s, {}) for r in runs)]
    has_ratio = any("physics_over_mujoco_warp" in r.get("ratios", {}) for r in runs)
    panels = len(sections) + has_ratio
    fig, axes = plt.subplots(1, panels, figsize=(4.5 * panels, 3.5), squeeze=False)
    worlds = sorted({r["worlds"] for r in runs})

    def series(n, value):
        return sorted((r["worlds"], value(r)) for r in runs if r["robots"] == n and value(r) is not None)

    def draw(ax, value, title, ylabel, log_y=True):
        for n in sorted({r["robots"] for r in runs}):
            pts = series(n, value)
            if pts:
                ax.plot(*zip(*pts), marker="o", label=f"N = {n}")
        ax.set(xscale="log", xlabel="worlds W", ylabel=ylabel, title=title)
        if log_y:
            ax.set_yscale("log")
        ax.set_xticks(worlds, [str(w) for w in worlds])
        ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
        ax.grid(alpha=0.3, which="both")
        ax.legend()

    for ax, section in zip(axes[0], sections):
        draw(ax, lambda r, s=section: r.get(s, {}).get("world_steps_per_s"), section, "world-steps/s")
    if has_ratio:
        ax = axes[0][-1]
        draw(ax, lambda r: r.get("ratios", {}).get("physics_over_mujoco_warp"), "newtoncarry / raw MuJoCo Warp",
             "speed ratio", log_y=False)
        ax.axhline(0.95, color="gray", ls="--", lw=1)
        ax.text(worlds[0], 0.955, "target 0.95", fontsize=8, color="gray")
    if runs:
        fig.suptitle(runs[0].get("device", ""), fontsize=9)
    fig.tight_layout()
    path = os.path.join(out_dir, "sweep.png")
    fig.savefig(path, dpi=110)
    return path


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", type=int, nargs="+", default=[2, 4, 6])
    p.add_argument("--worlds", type=int, nargs="+", default=[512, 2048, 8192])
    p.add_argument("--out", default="eval/results")
    p.add_argument("--device", default="cuda")
    p.add_argument("--sections", default="physics,mujoco_warp")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--plot-only", action="store_true")
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    if not args.plot_only:
        for n in args.robots:
            for w in args.worlds:
                path = os.path.join(args.out, f"bench_n{n}_w{w}.json")
                cmd = [sys.executable, "-m", "eval.bench", "--robots", str(n), "--worlds", str(w), "--device",
                       args.device, "--sections", args.sections, "--repeats", str(args.repeats), "--json", path]
                print("[sweep]", " ".join(cmd[1:]), flush=True)
                subprocess.run(cmd, check=False)
    print("[sweep] wrote", plot(args.out))


if __name__ == "__main__":
    main()
