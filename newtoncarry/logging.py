"""Run logger: ``metrics.csv`` + TensorBoard scalars (tensorboardX), and the readers of its logs.

CSV policy: columns are the union of all keys logged so far, ``step`` first, then keys in
order of first appearance. When a row brings new keys the file is rewritten once with the
widened header (atomically: temp file + ``os.replace``); earlier rows get empty cells for
columns they did not have. Rows are flushed as they are written; values are written by
:func:`csv_value` (six significant digits).

Resume: ``RunLogger(out_dir, resume_step=k)`` keeps the existing CSV rows with ``step <= k``
(dropping rows a crashed run logged after its last checkpoint), appends after them without a
second header, and opens TensorBoard with ``purge_step=k + 1`` so that stale events past the
checkpoint are hidden. Steps are whatever the caller passes (the runner passes the completed
iteration count, so a resumed run continues the numbering).

A policy kept in the tree (``scenarios.keep_policy``) holds its log gzipped, ``metrics.csv.gz``;
:func:`open_metrics`, :func:`read_columns` and :func:`policy_metrics` read either form.
"""

from __future__ import annotations

import csv
import gzip
import math
import os
import sys
from typing import Mapping, Optional

try:
    from tensorboardX import SummaryWriter
except ImportError:  # an install without tensorboardX: CSV only, said once below
    SummaryWriter = None


class RunLogger:
    def __init__(
        self,
        out_dir: str | os.PathLike,
        resume_step: Optional[int] = None,
        tensorboard: bool = True,
        csv_name: str = "metrics.csv",
    ):
        self.out_dir = os.fspath(out_dir)
        os.makedirs(self.out_dir, exist_ok=True)
        self.csv_path = os.path.join(self.out_dir, csv_name)
        self._fields: list[str] = ["step"]
        rows: list[dict] = []
        if resume_step is not None and os.path.exists(self.csv_path):
            with open(self.csv_path, newline="") as f:
                reader = csv.DictReader(f)
                self._fields = list(reader.fieldnames or ["step"])
                rows = [r for r in reader if r.get("step") and int(float(r["step"])) <= resume_step]
        self._rewrite(rows)
        self._writer = (
            SummaryWriter(
                logdir=os.path.join(self.out_dir, "tb"),
                purge_step=None if resume_step is None else resume_step + 1,
            )
            if tensorboard and SummaryWriter is not None
            else None
        )

    def _rewrite(self, rows: list[dict]) -> None:
        """(Re)write the CSV with the current header and ``rows``, then reopen for appending."""
        if getattr(self, "_file", None) is not None:
            self._file.close()
        write_csv(self.csv_path, self._fields, rows)
        self._file = open(self.csv_path, "a", newline="")
        self._csv = csv.DictWriter(self._file, fieldnames=self._fields, restval="")

    def log(self, metrics: Mapping[str, float], step: int) -> None:
        """Log one row of scalars (anything ``float()`` accepts) at ``step``."""
        values = {k: float(v) for k, v in metrics.items()}
        new_keys = [k for k in values if k not in self._fields]
        if new_keys:
            self._file.close()
            self._file = None
            with open(self.csv_path, newline="") as f:
                old_rows = list(csv.DictReader(f))
            self._fields = self._fields + new_keys
            self._rewrite(old_rows)
        self._csv.writerow({"step": int(step), **{k: csv_value(v) for k, v in values.items()}})
        self._file.flush()
        if self._writer is not None:
            for k, v in values.items():
                if math.isfinite(v):
                    self._writer.add_scalar(k, v, int(step))

    def flush(self) -> None:
        self._file.flush()
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> "RunLogger":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def progress_bar(iterable=None, *, total=None, desc: str, unit: str, enabled: bool = True,
                 leave: bool = True, stream=None):
    """A tqdm bar for long work. Written to a file or pipe (a GPU call's log) instead of a
    terminal, it redraws once every 30 s instead of ten times a second, so the log stays
    readable."""
    from tqdm.auto import tqdm

    stream = sys.stderr if stream is None else stream
    terminal = hasattr(stream, "isatty") and stream.isatty()
    return tqdm(iterable, total=total, desc=desc, unit=unit, leave=leave, disable=not enabled,
                file=stream, mininterval=0.1 if terminal else 30.0)


def csv_value(v: float) -> str:
    """A logged scalar as text: whole numbers (steps, sample counts) in full, the rest to six
    significant digits (a log, not a checkpoint: half the bytes of ``repr``, and a policy folder
    carries its whole training's log)."""
    if math.isfinite(v) and v == int(v) and abs(v) < 1e15:
        return str(int(v))
    return format(v, ".6g")


METRICS_FILES = ("metrics.csv.gz", "metrics.csv")
"""A policy folder's training log: gzipped where the policy is kept in the tree, plain in a run's export."""


def open_metrics(path: str):
    """A ``metrics.csv`` or ``metrics.csv.gz`` opened for reading as text."""
    return gzip.open(path, "rt", newline="") if path.endswith(".gz") else open(path, newline="")


def policy_metrics(directory: str) -> Optional[str]:
    """The path of the training log in a policy folder (:data:`METRICS_FILES`), None without one."""
    for name in METRICS_FILES:
        path = os.path.join(directory, name)
        if os.path.isfile(path):
            return path
    return None


def read_columns(path: str, names: list[str]) -> dict[str, list[float]]:
    """``{name: per-row float}`` of a metrics log's columns ``names``; an empty or absent cell is NaN."""
    out = {n: [] for n in names}
    with open_metrics(path) as f:
        for row in csv.DictReader(f):
            for n in names:
                value = row.get(n, "")
                out[n].append(float(value) if value not in ("", None) else float("nan"))
    return out


def chain_csv(earlier: Optional[str], run: Optional[str], out: str) -> int:
    """Write ``out``: the rows of ``earlier`` (the metrics of the runs a run continued, or
    None / a missing file) followed by ``run``'s, whose steps are shifted past ``earlier``'s
    last step, so that one file holds a policy's whole training. Columns are the union
    (``earlier``'s first); the write is atomic. Returns the number of rows written."""
    def read(path):
        if path is None or not os.path.exists(path):
            return [], []
        with open_metrics(path) as f:
            reader = csv.DictReader(f)
            return list(reader.fieldnames or []), [r for r in reader if r.get("step")]

    fields, rows = read(earlier)
    run_fields, run_rows = read(run)
    offset = int(float(rows[-1]["step"])) if rows else 0
    rows += [{**r, "step": str(int(float(r["step"])) + offset)} for r in run_rows]
    fields = (fields or ["step"]) + [k for k in run_fields if k not in fields and k != "step"]
    write_csv(out, fields, rows)
    return len(rows)


def write_csv(path: str, fields: list[str], rows: list[dict]) -> None:
    """Write ``rows`` under the header ``fields`` (missing cells empty) atomically: temp file +
    ``os.replace``, so that a reader never sees half a file."""
    tmp = path + ".tmp"
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, restval="")
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def rolling_median(y, window: int = 15):
    """The median of each ``window`` iterations up to this one, NaNs left out: one world's solver
    blow-up (before the ``diverged`` termination existed) puts a single iteration at up to 10^9 m/s."""
    import numpy as np

    y = np.asarray(y, dtype=float)
    chunks = [y[max(i - window + 1, 0):i + 1] for i in range(len(y))]
    return np.array([np.nanmedian(c) if np.isfinite(c).any() else np.nan for c in chunks])
