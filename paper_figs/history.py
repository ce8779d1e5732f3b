"""A policy's training history: the rows of its log and where each run, resume and recipe stage
began, on the log's step axis.

``policy.json``'s ``progress.calls`` lists every training call with its ``iterations``
[first, last]: a call with ``init_from`` starts a new run whose iterations restart at 1, a resumed
call goes on from the next iteration. A policy's log numbers its steps on across runs
(``newtoncarry.logging.chain_csv``), so iteration i of a run is step ``offset + i``, the offset
being the steps of the runs before it. A log kept before the chain existed holds only its last
runs; the steps before them are read from the policy it was started from (``init_from``) when
that folder still lists the very same calls for them, which makes them the same runs' rows.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import re
from typing import Optional

import numpy as np

from newtoncarry.logging import open_metrics, policy_metrics, read_columns

POLICY_FILE = "policy.json"  # algos.policy_file.META_FILE, read here as plain JSON (no JAX import)


@dataclasses.dataclass(frozen=True)
class Boundary:
    step: int  # the first step of the run, resumed call or stage
    kind: str  # "run" (a new run: --init-from or a fresh start), "resume" or "stage" (a recipe stage's run)
    label: str


@dataclasses.dataclass(frozen=True)
class Segment:
    """The rows of the log ``path`` with ``first <= step <= last`` (None: unbounded)."""
    path: str
    first: Optional[int] = None
    last: Optional[int] = None


def starts_run(call: dict) -> bool:
    """Whether a call began a new run (its iterations restart at 1), not a resumed one."""
    return not call.get("resumed") and (bool(call.get("init_from")) or int(call["iterations"][0]) == 1)


def call_steps(calls: list[dict]) -> list[tuple[int, int]]:
    """Each call's (first, last) step on the policy log's axis."""
    steps, offset, end = [], 0, 0
    for k, call in enumerate(calls):
        first, last = (int(i) for i in call["iterations"])
        if k and starts_run(call):
            offset = end
        steps.append((offset + first, offset + last))
        end = offset + last
    return steps


def source_policy(call: dict) -> Optional[str]:
    """The policy folder a call started from: its ``init_from`` (without a trailing note in
    brackets), else an ``--init-from`` on its command line; None for a fresh start."""
    source = call.get("init_from")
    if not source:
        found = re.search(r"--init-from\s+(\S+)", call.get("command", ""))
        source = found.group(1) if found else None
    return source.split(" (", 1)[0] if source else None


def short_name(policy_dir: str) -> str:
    """A policy folder as the labels name it: its path without a leading ``policies/``."""
    path = os.path.normpath(policy_dir)
    return path[len("policies/"):] if path.startswith("policies" + os.sep) else path


def stage_starts(progress: dict) -> list[tuple[int, str]]:
    """(first step, name) of each recipe stage in ``progress.recipe``: stage k's run starts after
    the iterations of the stages before it (the recipe's first stage starts the chain); the stage
    in training, not yet in ``stages``, after all of them."""
    recipe = progress.get("recipe") or {}
    stages = list(recipe.get("stages") or [])
    if recipe.get("stage") and recipe.get("stage_index", len(stages)) >= len(stages):
        stages.append({"name": recipe["stage"]})
    starts, step = [], 1
    for stage in stages:
        starts.append((step, str(stage["name"])))
        step += int(stage.get("iterations", 0))
    return starts


def boundaries(progress: dict) -> list[Boundary]:
    """Where each call of ``progress.calls`` began (a run, labelled with the policy it started
    from, or a resume); a run that begins a recipe stage is a ``stage`` labelled with its name."""
    calls = progress.get("calls") or []
    marks = []
    for call, (first, _) in zip(calls, call_steps(calls)):
        if starts_run(call):
            source = source_policy(call)
            marks.append(Boundary(first, "run", f"from {short_name(source)}" if source else "a fresh start"))
        else:
            marks.append(Boundary(first, "resume", "resumed"))
    by_step = {m.step: i for i, m in enumerate(marks) if m.kind == "run"}
    for step, name in stage_starts(progress):
        mark = Boundary(step, "stage", f"stage {name}")
        if step in by_step:
            marks[by_step[step]] = dataclasses.replace(mark, label=f"{mark.label}, {marks[by_step[step]].label}")
        else:
            marks.append(mark)
    return sorted(marks, key=lambda m: (m.step, m.kind != "resume"))


@dataclasses.dataclass(frozen=True)
class History:
    """A training log to draw: its segments in step order, and the boundaries marked on it."""
    segments: tuple[Segment, ...]
    boundaries: tuple[Boundary, ...] = ()
    policy: Optional[str] = None  # the policy folder, None for a bare log
    samples: Optional[int] = None  # ``progress.samples_total``

    @property
    def inputs(self) -> list[str]:
        """Every file the history reads."""
        return ([os.path.join(self.policy, POLICY_FILE)] if self.policy else []) + [s.path for s in self.segments]

    def header(self) -> list[str]:
        """The columns of every segment's log (the first's order, then the others')."""
        names: list[str] = []
        for segment in self.segments:
            with open_metrics(segment.path) as f:
                names += [n for n in (csv.DictReader(f).fieldnames or []) if n not in names]
        return names

    def segment_columns(self, names: list[str]) -> list[tuple[Segment, dict[str, np.ndarray]]]:
        """Each segment with ``{name: its rows' values}`` (NaN where its log lacks the column),
        ``step`` included."""
        out = []
        for segment in self.segments:
            cols = {k: np.asarray(v, dtype=float) for k, v in read_columns(segment.path, ["step", *names]).items()}
            keep = np.ones(len(cols["step"]), bool)
            if segment.first is not None:
                keep &= cols["step"] >= segment.first
            if segment.last is not None:
                keep &= cols["step"] <= segment.last
            out.append((segment, {k: v[keep] for k, v in cols.items()}))
        return out

    def columns(self, names: list[str]) -> dict[str, np.ndarray]:
        """``{name: values over the whole history}``, ``step`` included."""
        parts = self.segment_columns(names)
        return {k: np.concatenate([cols[k] for _, cols in parts]) for k in ["step", *names]}

    def run_starts(self) -> list[int]:
        """The first step of each run and stage (where episodes, curricula and compilation restart)."""
        return [m.step for m in self.boundaries if m.kind != "resume"]


def log_history(path: str) -> History:
    """A log file's history: its policy's (:func:`policy_history`) when it is the log of a policy
    folder, else the file alone with no boundaries."""
    directory = os.path.dirname(os.path.abspath(path))
    log = policy_metrics(directory) if os.path.isfile(os.path.join(directory, POLICY_FILE)) else None
    if log is not None and os.path.samefile(log, path):
        return policy_history(os.path.dirname(path) or ".")
    return History((Segment(path),))


def policy_history(policy_dir: str, _seen: frozenset = frozenset()) -> History:
    """The history of a policy folder: its log (no segment without one), the earlier runs' rows
    from the ``init_from`` policy where its own log starts later (see the module's docstring),
    and the boundaries of ``progress.calls``."""
    with open(os.path.join(policy_dir, POLICY_FILE)) as f:
        progress = json.load(f).get("progress") or {}
    calls = progress.get("calls") or []
    log = policy_metrics(policy_dir)
    segments: tuple[Segment, ...] = ()
    if log is not None:
        steps = read_columns(log, ["step"])["step"]
        first = int(min(steps)) if steps else 1
        earlier = earlier_segments(calls, first, _seen | {os.path.realpath(policy_dir)}) if first > 1 else ()
        segments = (*earlier, Segment(log))
    return History(segments, tuple(boundaries(progress)), policy_dir, progress.get("samples_total"))


def earlier_segments(calls: list[dict], before: int, seen: frozenset) -> tuple[Segment, ...]:
    """The rows of steps ``1 .. before - 1`` from a policy the calls started from whose own
    ``progress.calls`` begin with the calls of those steps (empty if none does)."""
    shared = [c for c, (_, last) in zip(calls, call_steps(calls)) if last < before]
    if not shared or call_steps(shared)[-1][1] != before - 1:
        return ()  # the log does not start at a call's start: no call list says whose rows those are
    sources = [source_policy(c) for c in reversed(calls) if starts_run(c)]
    for source in dict.fromkeys(s for s in sources if s):
        if os.path.realpath(source) in seen or not os.path.isfile(os.path.join(source, POLICY_FILE)):
            continue
        with open(os.path.join(source, POLICY_FILE)) as f:
            theirs = (json.load(f).get("progress") or {}).get("calls") or []
        if theirs[:len(shared)] != shared:
            continue
        history = policy_history(source, seen)
        segments = tuple(dataclasses.replace(s, last=before - 1 if s.last is None else min(s.last, before - 1))
                         for s in history.segments if s.first is None or s.first < before)
        if segments:
            return segments
    return ()
