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

    runs = [json.load(open(p)) for p in sorted(glob.glob(os.path.join(out_dir, "bench_n*_w*.json")))]
    sections = [s for s in ("physics", "mujoco_warp", "mjx") if any("world_steps_per_s" in r.get(s, {}) for r in runs)]
    fig, axes = plt.subplots(1, len(sections), figsize=(4.5 * len(sections), 3.5), squeeze=False)
    for ax, section in zip(axes[0], sections):
        for n in sorted({r["robots"] for r in runs}):
            pts = sorted((r["worlds"], r[section]["world_steps_per_s"]) for r in runs
                         if r["robots"] == n and "world_steps_per_s" in r.get(section, {}))
            if pts:
                ax.plot(*zip(*pts), marker="o", label=f"N = {n}")
        ax.set(xscale="log", yscale="log", xlabel="worlds W", ylabel="world-steps/s", title=section)
        ax.grid(alpha=0.3, which="both")
        ax.legend()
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
