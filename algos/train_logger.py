"""The training loop's per-iteration logging: one metrics row (rollout and update scalars, walking
metrics, timings, peak device memory) to the history, ``metrics.csv`` and TensorBoard, the
progress bar's postfix, and a plain report line every few iterations for log files."""

from __future__ import annotations

import math
import os
from typing import Iterator, Optional, Sequence

from newtoncarry.logging import RunLogger, progress_bar
from newtoncarry.mdp.metrics import walking_metrics
from newtoncarry.sim.device_memory import peak_memory_gb


class TrainLogger:
    """Logs iterations ``start + 1 .. start + iterations`` of a run in ``out_dir``. ``resumed``:
    the run continues from its checkpoint at ``start`` (the CSV drops rows logged after it).
    ``metric_prefixes``: where each team size's metrics come (``RolloutGroup.metric_prefixes``),
    each of which gets its walking metrics."""

    def __init__(self, out_dir: str | os.PathLike, start: int, iterations: int, resumed: bool,
                 samples_per_iteration: int, metric_prefixes: Sequence[str] = ("",), log_every: int = 1,
                 report_every: Optional[int] = None, progress: bool = True):
        self.start, self.samples_per_iteration = start, samples_per_iteration
        self.metric_prefixes, self.log_every, self.report_every = tuple(metric_prefixes), log_every, report_every
        self.history: list[dict] = []
        self._writer = RunLogger(out_dir, resume_step=start if resumed else None)
        self._bar = progress_bar(range(start, start + iterations), desc="ppo", unit="it", enabled=progress)

    def iterations(self) -> Iterator[int]:
        """The run's iteration slots, drawn as the progress bar."""
        return iter(self._bar)

    def record(self, iteration: int, rollout_metrics: dict, update_metrics: dict, times: dict) -> dict:
        """The iteration's metrics row (``times``: ``rollout_s``, ``update_s``), kept in the history and
        written every ``log_every`` iterations; returned for the loop's checks."""
        metrics = {**rollout_metrics, **update_metrics}
        for prefix in self.metric_prefixes:  # pooled, and each team size's in a mixed run
            own = {k[len(prefix):]: v for k, v in metrics.items() if k.startswith(prefix)}
            metrics.update({prefix + k: v for k, v in walking_metrics(own).items()})
        rollout_s, update_s = times["rollout_s"], times["update_s"]
        metrics.update({
            "perf/rollout_time_s": rollout_s,
            "perf/update_time_s": update_s,
            "perf/samples_per_s": self.samples_per_iteration / (rollout_s + update_s),
            "perf/total_samples": float(iteration * self.samples_per_iteration),
        })
        memory_gb = peak_memory_gb()  # GPU only: what a run of this size needs on a card
        if memory_gb is not None:
            metrics["perf/peak_memory_gb"] = memory_gb
        self.history.append({"iteration": iteration, **metrics})
        if (iteration - self.start) % self.log_every == 0:
            self._writer.log(metrics, step=iteration)
        return metrics

    def show(self, iteration: int, metrics: dict) -> None:
        """The bar's postfix, and every ``report_every`` iterations a report line."""
        self._bar.set_postfix(
            reward=f"{metrics['rollout/reward_mean']:.3f}",
            kl=f"{metrics['train/kl']:.4f}",
            lr=f"{metrics['train/learning_rate']:.1e}",
            refresh=False,  # shown at the bar's next redraw, so a log gets no line per iteration
        )
        if self.report_every and iteration % self.report_every == 0:
            self.write(report_line(iteration, metrics))

    def write(self, line: str) -> None:
        """``line`` on its own line, not glued to the bar's."""
        self._bar.write(line)

    def close(self) -> None:
        self._writer.close()
        self._bar.close()


def report_line(iteration: int, metrics: dict) -> str:
    """One line of the walking metrics and throughput for a log file ("-" for a value with no
    data yet, such as the walking metrics before any episode ended)."""
    def get(key: str, spec: str, scale: float = 1.0) -> str:
        value = metrics.get(key, float("nan")) * scale
        return format(value, spec) if math.isfinite(value) else "-"

    return (f"it {iteration}: xy rmse {get('walk/xy_vel_rmse', '.3f')} m/s (motionless "
            f"{get('walk/xy_vel_rmse_motionless', '.3f')}), yaw rmse {get('walk/yaw_rate_rmse', '.3f')} rad/s "
            f"({get('walk/yaw_rate_rmse_motionless', '.3f')}), distance ratio {get('walk/distance_ratio', '.2f')}, "
            f"swing {get('walk/swing_height_m', '.1f', 100.0)} cm, "
            f"episode {get('episode/length_s@done', '.1f')} s, reward {get('rollout/reward_mean', '.4f')}, "
            f"entropy {get('train/entropy', '.2f')}, lr {get('train/learning_rate', '.1e')}, "
            f"{get('perf/samples_per_s', '.0f')} samples/s")
