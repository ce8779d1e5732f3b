"""Summaries of a training run's metrics log (``metrics.csv`` or ``metrics.csv.gz``), for the
tables of the recipe A/B and the lines ``scenarios.keep_policy`` prints."""

from __future__ import annotations

import numpy as np

from newtoncarry.logging import read_columns
from newtoncarry.mdp.metrics import WALKING_METRICS


def training_tail(metrics_csv: str, tail: int, prefix: str = "") -> dict:
    """Median of the walking metrics (and episode length, entropy, throughput) over the last
    ``tail`` logged iterations, with the iteration and sample counts reached. ``prefix``: one
    team size's own walking, episode and entropy columns of a mixed-size run
    (``newtoncarry.mdp.metrics.team_size_prefix``); the throughput stays pooled."""
    keys = (*(prefix + k for k in (*WALKING_METRICS, "episode/length_s@done", "train/entropy")),
            "perf/samples_per_s", "perf/rollout_time_s", "perf/update_time_s", "perf/peak_memory_gb")
    cols = read_columns(metrics_csv, ["step", "perf/total_samples", *keys])
    if not cols["step"]:
        return {}

    def median(key):  # the median: one world's solver blow-up can put an iteration's mean at 10^9 m/s
        values = np.asarray(cols[key][-tail:])
        return float(np.nanmedian(values)) if np.isfinite(values).any() else float("nan")

    return {"iterations": int(cols["step"][-1]), "samples": cols["perf/total_samples"][-1],
            **{k: median(k) for k in keys}}
