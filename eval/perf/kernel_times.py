"""Per-op device time of a compiled JAX program, read from a JAX profiler trace: which kernels
(on the CPU, which HLO ops) a program's time is spent in, where XLA's cost analysis only says
what the compiler counts (flops, bytes), not what the device takes for them.

    compiled = jax.jit(f).lower(*args).compile()
    kernel_times(compiled, *args, repeats=10, top=20)   # {"ops": [...], "traced_s_per_call": ...}

A trace kept by ``kernel_times(..., keep_trace=FILE)`` (``eval.perf.profile_iteration --keep-trace``),
with the program's HLO text beside it (``FILE.hlo.txt``), is read again offline:

    python -m eval.perf.kernel_times trace.json.gz --repeats 5 --top 25 [--hlo trace.json.gz.hlo.txt] [--json ops.json]

Device work: a GPU's kernels (its ``/device:GPU:N`` process's stream lines), else, on the CPU, the
host's events named for the program's HLO instructions (:func:`op_times` says which exactly).
"""

from __future__ import annotations

import glob
import gzip
import json
import os
import pathlib
import re
import shutil
import tempfile
import time

#: The length an op's HLO line is cut to.
HLO_CHARS = 300

#: The JAX op an HLO line came from (its ``metadata={op_name="jit(f)/.../dot_general" ...}``).
_OP_NAME = re.compile(r'op_name="([^"]*)"')

#: ``  %name = type op(...)``, ``ROOT name = ...``: an instruction's name (``%`` optional, as
#: in the short and long forms of HLO text); computation headers (``%name (p: ...) -> ...``) have
#: no ``=`` after the name.
_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%?([A-Za-z_][\w.\-]*)\s*=\s")


def _key(name: str) -> str:
    """A name as kernels spell it: a GPU fusion's kernel is its instruction's name with the
    dots (and dashes) made underscores (``loop_add_fusion.3`` runs as ``loop_add_fusion_3``)."""
    return re.sub(r"[.\-]", "_", name)


def hlo_instructions(hlo_text: str) -> dict:
    """``{instruction name: its line}`` of every computation in an HLO module's text."""
    out = {}
    for line in hlo_text.splitlines():
        m = _INSTRUCTION.match(line)
        if m:
            out.setdefault(m.group(1), line.strip())
    return out


def _op_name(line: str) -> str | None:
    """The JAX op (``jit(f)/module/.../op``) an HLO line's metadata names, if it names one: which
    part of the model a kernel runs."""
    m = _OP_NAME.search(line)
    return m.group(1)[:HLO_CHARS] if m else None


def _names(events: list, kind: str) -> dict:
    """``process_name`` (``{pid: name}``) or ``thread_name`` (``{(pid, tid): name}``) metadata."""
    return {e.get("pid") if kind == "process_name" else (e.get("pid"), e.get("tid")):
            (e.get("args") or {}).get("name", "") for e in events if e.get("ph") == "M" and e.get("name") == kind}


def _device_threads(events: list) -> set:
    """The ``(pid, tid)`` lines of device work: on each ``/device:`` process other than a CPU, its
    ``Stream #`` lines (a GPU's: the ``XLA Ops`` and ``XLA Modules`` lines beside them are the same
    kernels grouped again), else its ``XLA Ops`` line, else all of its lines."""
    processes, threads = _names(events, "process_name"), _names(events, "thread_name")
    lines = {}
    for e in events:
        pid = e.get("pid")
        name = processes.get(pid, "")
        if e.get("ph") == "X" and name.startswith("/device:") and "CPU" not in name:
            lines.setdefault(pid, set()).add((pid, e.get("tid")))
    chosen = set()
    for pid, pid_lines in lines.items():
        streams = {t for t in pid_lines if threads.get(t, "").startswith("Stream")}
        ops = {t for t in pid_lines if threads.get(t, "") == "XLA Ops"}
        chosen |= streams or ops or pid_lines
    return chosen


def _leaves(events: list) -> list:
    """The events that hold no other event of the list on their thread: on the CPU a ``while``
    (or ``call``) op's event holds its body's ops on the thread it started on, and its loop may go
    on on another thread, so only the innermost events count each op's time once."""
    by_thread = {}
    for i, e in enumerate(events):
        by_thread.setdefault((e.get("pid"), e.get("tid")), []).append(i)
    holders = set()
    for idx in by_thread.values():
        idx.sort(key=lambda i: (events[i]["ts"], -events[i]["dur"]))
        stack = []  # the events that may still hold the next one, outermost first
        for i in idx:
            start, end = events[i]["ts"], events[i]["ts"] + events[i]["dur"]
            # drop those that ended before it starts or that it outlasts (a neighbour, not a holder)
            while stack and (stack[-1][1] <= start or stack[-1][1] < end):
                stack.pop()
            if stack and events[i]["dur"] > 0:
                holders.add(stack[-1][0])
            stack.append((i, end))
    return [e for i, e in enumerate(events) if i not in holders]


def _busy_us(events: list) -> float:
    """Microseconds in which at least one of ``events`` ran (their intervals' union)."""
    total, reach = 0.0, float("-inf")
    for start, end in sorted((e["ts"], e["ts"] + e["dur"]) for e in events):
        if end > reach:
            total += end - max(start, reach)
            reach = end
    return total


def _op_key(event: dict, by_key: dict) -> str:
    """What an event is grouped by: the instruction its name is (a fusion's kernel, also inside a
    CUDA graph, whose ``hlo_op`` is then the graph's ``command_buffer``), else its ``hlo_op``
    argument (a library kernel's custom-call) unless that is a command buffer, else its name."""
    name = str(event.get("name", ""))
    if _key(name) in by_key:
        return by_key[_key(name)]
    hlo_op = str((event.get("args") or {}).get("hlo_op") or "")
    return hlo_op if hlo_op and not hlo_op.startswith("command_buffer") else name


def op_times(events: list, instructions: dict, repeats: int, top: int, scopes: tuple = ()) -> dict:
    """Device time per op of ``repeats`` calls of one program, from a trace's events (Chrome trace
    format) and ``hlo_instructions`` of its HLO text.

    The counted events are the device lines' (``_device_threads``) or, where there are none,
    those of any other process whose ``args["hlo_op"]`` or name is an instruction (the CPU backend
    runs its ops as host events); of them only the leaves (``_leaves``). They are grouped by
    ``_op_key`` (the instruction a kernel is): ``s_per_call`` is a group's summed duration over ``repeats``,
    ``calls_per_call`` its events over ``repeats``, ``name`` its kernel (event name) of the most
    time, ``kernels`` how many kernel names it has, ``hlo`` and ``op_name`` its instruction's line
    and the JAX op that line's metadata names, ``details`` a GPU kernel's launch (registers, grid,
    block: the trace's ``kernel_details``, else None). ``traced_s_per_call`` is all counted events'
    summed duration over ``repeats`` (device time: streams or threads that overlap add up), so the
    ``top`` ops' ``s_per_call`` plus ``other_s_per_call`` is it, and ``share`` is the part of it;
    ``busy_s_per_call`` is the union of their intervals over ``repeats``. ``scopes``: for each
    string, the time and share of all ops (not only the top) whose ``op_name`` holds it (a module's
    name: the part of the program's time in that module, as far as a fusion's op names it)."""
    by_key = {_key(name): name for name in instructions}
    complete = [e for e in events if e.get("ph") == "X" and isinstance(e.get("dur"), (int, float))
                and isinstance(e.get("ts"), (int, float))]
    device = _device_threads(events)
    counted = [e for e in complete if (e.get("pid"), e.get("tid")) in device]
    source = "device"
    if not counted:
        source = "host"
        counted = [e for e in complete if _key(_op_key(e, by_key)) in by_key]
    counted = _leaves(counted)
    out = {"repeats": repeats, "source": source}
    if not counted:
        return {**out, "traced_s_per_call": 0.0, "busy_s_per_call": 0.0, "ops": [], "other_s_per_call": 0.0,
                "scopes": {scope: {"s_per_call": 0.0, "share": 0.0} for scope in scopes},
                "note": "no device events in the trace (no /device: process and no event named for an HLO "
                        "instruction of the program)"}
    groups = {}
    for e in counted:
        g = groups.setdefault(_op_key(e, by_key), {"us": 0.0, "events": 0, "kernels": {}, "details": {}})
        g["details"].setdefault(e.get("name", ""), (e.get("args") or {}).get("kernel_details"))
        g["us"] += e["dur"]
        g["events"] += 1
        g["kernels"][e.get("name", "")] = g["kernels"].get(e.get("name", ""), 0.0) + e["dur"]
    total_us = sum(g["us"] for g in groups.values())
    ops = []
    for key, g in sorted(groups.items(), key=lambda kv: -kv[1]["us"]):
        kernel = max(g["kernels"], key=g["kernels"].get)
        # a kernel's hlo_op is its instruction; a kernel with none may still be named for one
        hlo_op = by_key.get(_key(key)) or by_key.get(_key(kernel))
        ops.append({"name": kernel, "hlo_op": hlo_op, "kernels": len(g["kernels"]),
                    "calls_per_call": g["events"] / repeats, "s_per_call": g["us"] * 1e-6 / repeats,
                    "share": g["us"] / total_us if total_us > 0 else 0.0,
                    "hlo": None if hlo_op is None else instructions[hlo_op][:HLO_CHARS],
                    "op_name": _op_name(instructions.get(hlo_op, "")), "details": g["details"][kernel]})
    traced = total_us * 1e-6 / repeats
    shown = ops[:max(top, 0)]
    in_scope = {scope: [op for op in ops if scope in (op["op_name"] or "")] for scope in scopes}
    return {**out, "traced_s_per_call": traced, "busy_s_per_call": _busy_us(counted) * 1e-6 / repeats,
            "ops": shown, "other_s_per_call": max(traced - sum(op["s_per_call"] for op in shown), 0.0),
            "scopes": {scope: {"s_per_call": sum(op["s_per_call"] for op in in_ops),
                               "share": sum(op["share"] for op in in_ops)} for scope, in_ops in in_scope.items()}}


def trace_path(log_dir: str) -> str | None:
    """The newest ``perfetto_trace.json.gz`` that ``jax.profiler.trace(log_dir,
    create_perfetto_trace=True)`` wrote (``log_dir/plugins/profile/<timestamp>/``), if any."""
    paths = glob.glob(os.path.join(log_dir, "plugins", "profile", "*", "perfetto_trace.json.gz"))
    return max(paths, key=os.path.getmtime) if paths else None


def read_events(path: str) -> list:
    """The events of a gzipped trace file (Chrome trace format: ``{"traceEvents": [...]}`` or a list)."""
    with gzip.open(path, "rt") as f:
        trace = json.load(f)
    return trace.get("traceEvents", []) if isinstance(trace, dict) else list(trace)


def load_trace(log_dir: str) -> list:
    """The events of ``trace_path(log_dir)``; ``[]`` if there is none."""
    path = trace_path(log_dir)
    return [] if path is None else read_events(path)


def kernel_times(compiled, *args, repeats: int, top: int, scopes: tuple = (), keep_trace: str | None = None) -> dict:
    """``op_times`` of ``repeats`` calls of ``compiled`` (a ``jax.jit(...).lower(...).compile()``)
    on ``args``, each ended by ``jax.block_until_ready``, traced after one untraced warm-up call;
    ``wall_s_per_call`` is the traced loop's wall time over ``repeats``, the profiler's overhead in
    it (and on a GPU more: under a profiler XLA runs its command buffers, CUDA graphs, a kernel at a
    time unless ``--xla_enable_command_buffers_during_profiling``; the kernels take what they take).
    The trace is written to a temporary folder and deleted (``keep_trace``: its perfetto file is
    first copied there and the program's HLO text to ``keep_trace.hlo.txt``, for ``main``); a
    trace that fails gives no ops and a ``note`` that says why."""
    import jax

    if repeats < 1:
        raise ValueError(f"repeats must be at least 1, got {repeats}")
    instructions = hlo_instructions(compiled.as_text())
    jax.block_until_ready(compiled(*args))  # a failing program fails here, not in the trace
    events, error, wall = [], None, 0.0
    with tempfile.TemporaryDirectory(prefix="kernel_times_") as log_dir:
        try:
            with jax.profiler.trace(log_dir, create_perfetto_trace=True):
                t0 = time.perf_counter()
                for _ in range(repeats):
                    jax.block_until_ready(compiled(*args))
                wall = time.perf_counter() - t0
            events = load_trace(log_dir)
            if keep_trace and events:
                shutil.copyfile(trace_path(log_dir), keep_trace)
                with open(f"{keep_trace}.hlo.txt", "w") as f:  # the names the offline table reads
                    f.write(compiled.as_text())
        # a profiler already running, a trace folder or file it could not write or read: no
        # table, and why
        except (RuntimeError, OSError, EOFError, ValueError) as e:
            error = f"{type(e).__name__}: {e}"
    out = op_times(events, instructions, repeats, top, scopes)
    out["wall_s_per_call"] = wall / repeats
    notes = [f"the trace failed ({error})"] if error else []
    if out["source"] == "host" and out["ops"] and jax.default_backend() != "cpu":
        # a GPU trace without kernels (no CUPTI): what is left are the host's launches of the ops
        notes.append(f"no {jax.default_backend()} kernels in the trace: these are host events named for the "
                     "ops (their launches), not device time")
    if notes or "note" in out:
        out["note"] = "; ".join(notes + ([out["note"]] if "note" in out else []))
    return out


def kernel_table(k: dict, what: str) -> list[str]:
    """Lines of a ``kernel_times`` (or ``op_times``) result: its top ops by time, each with its
    kernel, its HLO instruction and the JAX op that instruction came from (else its launch)."""
    calls = f"{k['repeats']} traced call{'' if k['repeats'] == 1 else 's'}"
    wall = f", {1e3 * k['wall_s_per_call']:.2f} ms wall" if "wall_s_per_call" in k else ""
    lines = ["", f"top ops of {what} by {k['source']} time ({calls}): "
                 f"{1e3 * k['traced_s_per_call']:.2f} ms of ops per call, {1e3 * k['busy_s_per_call']:.2f} ms busy{wall}"]
    lines += [f"  ops under {scope}: {1e3 * v['s_per_call']:.2f} ms per call, {v['share']:.1%} of the ops' time"
              for scope, v in k.get("scopes", {}).items()]
    lines += [f"  {k['note']}"] if "note" in k else [f"{'ms/call':>10} {'share':>6} {'calls':>6}  kernel, HLO, JAX op"]
    for op in k["ops"]:
        kernels = f" (+{op['kernels'] - 1} other kernels)" if op["kernels"] > 1 else ""
        lines.append(f"{1e3 * op['s_per_call']:>10.3f} {op['share']:>6.1%} {op['calls_per_call']:>6.1f}  "
                     f"{op['name'][:80]}{kernels}")
        texts = (op["hlo"], op["op_name"]) if op["hlo"] else (op.get("details"),)
        lines += [f"{'':>26}{text[:110]}" for text in texts if text]
    return lines


def main(argv=None) -> dict:
    import argparse

    p = argparse.ArgumentParser(prog="python -m eval.perf.kernel_times",
                                description="Tabulate a kept trace (eval.perf.profile_iteration --keep-trace) by op.")
    p.add_argument("trace", help="a perfetto_trace.json.gz")
    p.add_argument("--repeats", type=int, required=True, help="how many calls of the program the trace holds")
    p.add_argument("--hlo", default=None, help="the program's HLO text (default: TRACE.hlo.txt if it exists)")
    p.add_argument("--top", type=int, default=25)
    p.add_argument("--json", default=None, help="write the table here")
    args = p.parse_args(argv)
    if args.repeats < 1:
        p.error(f"--repeats must be at least 1, got {args.repeats}")
    hlo = args.hlo or (f"{args.trace}.hlo.txt" if os.path.isfile(f"{args.trace}.hlo.txt") else None)
    try:
        events = read_events(args.trace)
        text = "" if hlo is None else pathlib.Path(hlo).read_text()
    except (OSError, EOFError, ValueError) as e:  # not there, not gzip, not JSON (only OSError names a file)
        p.exit(2, f"{p.prog}: error: cannot read {getattr(e, 'filename', None) or args.trace}: {e}\n")
    out = {"trace": args.trace, "hlo": hlo, **op_times(events, hlo_instructions(text), args.repeats, args.top)}
    print("\n".join(kernel_table(out, os.path.basename(args.trace))[1:]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
