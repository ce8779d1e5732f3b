"""Figs. 4 and 6 of the paper from a run's ``metrics.csv``: mean velocity-tracking reward
(maximum 1) and mean total reward per PPO iteration.

    python -m paper_figs.learning_curve RUN_DIR/metrics.csv --out paper_figs/learning_curve.png

Reads only the metrics file (no simulation, no checkpoint).
"""

from __future__ import annotations

import argparse
import csv


def read_columns(path: str, names: list[str]) -> dict[str, list[float]]:
    out = {n: [] for n in names}
    with open(path) as f:
        for row in csv.DictReader(f):
            for n in names:
                value = row.get(n, "")
                out[n].append(float(value) if value not in ("", None) else float("nan"))
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("metrics", help="metrics.csv of a run")
    p.add_argument("--out", default="paper_figs/learning_curve.png")
    args = p.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = read_columns(args.metrics, ["step", "tracking", "rollout/reward_mean"])
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    axes[0].plot(cols["step"], cols["tracking"])
    axes[0].set(xlabel="PPO iteration", ylabel="mean velocity tracking (max 1)", ylim=(0, 1.02),
                title="Fig. 4: velocity tracking")
    axes[1].plot(cols["step"], cols["rollout/reward_mean"])
    axes[1].set(xlabel="PPO iteration", ylabel="mean reward per step", title="Fig. 6: total reward")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
