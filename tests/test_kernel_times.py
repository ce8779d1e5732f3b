"""``eval.perf.kernel_times`` finds a program's ops in a JAX profiler trace: on the CPU (run here) the
host events named for its HLO instructions, leaf ones only; on a GPU (hand-written events in the
trace's format) the kernels of the device's stream lines, grouped by the instruction each is; and
its command line reads a kept trace again."""

from __future__ import annotations

import gzip
import json
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eval.perf.kernel_times import hlo_instructions, kernel_times, op_times
from eval.perf.kernel_times import main as kernel_main

HLO = """HloModule jit_f, entry_computation_layout={(f32[8]{0})->f32[8]{0}}

%fused_computation (param_0.2: f32[8,8]) -> f32[] {
  %param_0.2 = f32[8,8]{1,0} parameter(0)
  ROOT %dot_general.0 = f32[8,8]{1,0} dot(%param_0.2, %param_0.2), lhs_contracting_dims={1}
}

ENTRY %main.2 (x.1: f32[8,8]) -> f32[8,8] {
  %x.1 = f32[8,8]{1,0} parameter(0), metadata={op_name="x"}
  ROOT %loop_add_fusion.3 = f32[8,8]{1,0} fusion(%x.1), kind=kLoop, calls=%fused_computation
}

ENTRY main.3 {
  custom-call.5 = f32[8,8]{1,0} custom-call(x.1), custom_call_target="__cublas$gemm"
  ROOT tuple.1 = (f32[8,8]{1,0}) tuple(custom-call.5)
}
"""


def test_hlo_instructions_are_named_with_or_without_percent_and_headers_are_not():
    names = hlo_instructions(HLO)
    assert set(names) == {"param_0.2", "dot_general.0", "x.1", "loop_add_fusion.3", "custom-call.5", "tuple.1"}
    assert names["loop_add_fusion.3"].startswith("ROOT %loop_add_fusion.3 = f32[8,8]{1,0} fusion(")
    assert names["custom-call.5"].startswith("custom-call.5 = f32[8,8]")


def _computation(hlo_text: str, name: str) -> str:
    """The body of computation ``name`` in an HLO module's text."""
    m = re.search(rf"^%?{re.escape(name)} .*?\{{\n(.*?)\n\}}", hlo_text, re.M | re.S)
    return m.group(1) if m else ""


def _holds_a_dot(hlo_text: str, line: str) -> bool:
    """An instruction is a dot, or a fusion whose computation holds one."""
    called = re.search(r"calls=%?([\w.\-]+)", line)
    return " dot(" in line or (called is not None and " dot(" in _computation(hlo_text, called.group(1)))


def test_a_matmul_outweighs_an_elementwise_op_and_the_shares_add_up():
    a, v = np.ones((384, 384), np.float32), np.ones((16,), np.float32)
    compiled = jax.jit(lambda a, v: ((a @ a).sum(), jnp.sin(v))).lower(a, v).compile()
    out = kernel_times(compiled, a, v, repeats=3, top=10)
    assert out["source"] == "host" and out["repeats"] == 3 and "note" not in out
    ops = out["ops"]
    assert len(ops) >= 2 and all(op["hlo_op"] in hlo_instructions(compiled.as_text()) for op in ops)
    assert _holds_a_dot(compiled.as_text(), ops[0]["hlo"])  # the largest op is the matmul's
    sine = [op for op in ops if "sin" in op["hlo"]]
    assert len(sine) == 1 and sine[0]["s_per_call"] < ops[0]["s_per_call"]
    for op in ops:
        assert op["calls_per_call"] == 1.0 and op["s_per_call"] > 0 and 0 < op["share"] <= 1
    times = [op["s_per_call"] for op in ops]
    assert times == sorted(times, reverse=True)
    # every op is listed, so they make up the traced time; busy time is within the traced calls' wall time
    assert sum(op["share"] for op in ops) == pytest.approx(1.0) and out["other_s_per_call"] == pytest.approx(0.0)
    assert sum(times) == pytest.approx(out["traced_s_per_call"])
    assert 0 < out["busy_s_per_call"] <= out["wall_s_per_call"]
    # only the top op listed: the rest is "other"
    first = kernel_times(compiled, a, v, repeats=2, top=1)
    assert len(first["ops"]) == 1 and first["ops"][0]["calls_per_call"] == 1.0
    assert first["ops"][0]["s_per_call"] + first["other_s_per_call"] == pytest.approx(first["traced_s_per_call"])


def test_a_loops_body_ops_count_once_per_iteration_and_the_loop_not_at_all():
    """XLA:CPU's ``while`` op event holds its body's op events on its thread (and its loop may go on
    on another): only the body's ops count."""
    a = np.ones((128, 128), np.float32) / 128

    def f(a):
        return jax.lax.scan(lambda c, _: (jnp.tanh(c @ a), None), a, None, length=3)[0]

    compiled = jax.jit(f).lower(a).compile()
    out = kernel_times(compiled, a, repeats=2, top=50)
    assert not [op for op in out["ops"] if " while(" in op["hlo"]]
    assert max(op["calls_per_call"] for op in out["ops"]) == 3.0  # the body's ops, once per step
    assert [op["calls_per_call"] for op in out["ops"] if _holds_a_dot(compiled.as_text(), op["hlo"])] == [3.0]


def _meta(pid, process, threads):
    return [{"ph": "M", "pid": pid, "name": "process_name", "args": {"name": process}}] + [
        {"ph": "M", "pid": pid, "tid": tid, "name": "thread_name", "args": {"name": name}}
        for tid, name in threads.items()]


def _x(pid, tid, ts, dur, name, **args):
    return {"ph": "X", "pid": pid, "tid": tid, "ts": ts, "dur": dur, "name": name, "args": args}


def test_a_gpu_trace_counts_the_stream_kernels_grouped_by_hlo_op_and_nothing_of_the_host():
    instructions = hlo_instructions(HLO)
    events = _meta(1, "/device:GPU:0", {1: "Stream #13(Compute)", 2: "Stream #14(MemcpyD2D)", 1001: "XLA Ops",
                                        1002: "XLA Modules"})
    events += _meta(701, "/host:CPU", {5: "tf_XLAPjRtGpuClient"})
    for call in range(2):  # two calls, 100 us apart
        t = 100.0 * call
        events += [
            # a fusion's kernel named for it (dots made underscores), with no hlo_op argument
            _x(1, 1, t, 10.0, "loop_add_fusion_3"),
            # a gemm's two kernels, one op; the second starts a hair before the first ends
            _x(1, 1, t + 10.0, 30.0, "sm90_xmma_gemm_f32f32_tn", hlo_op="custom-call.5", hlo_module="jit_f"),
            _x(1, 1, t + 39.999, 5.0, "splitKreduce_kernel", hlo_op="custom-call.5", hlo_module="jit_f"),
            _x(1, 2, t + 50.0, 1.0, "MemcpyD2D"),
            # the same kernels again on the derived lines, and the host's launches named for the ops
            _x(1, 1001, t, 10.0, "loop_add_fusion.3"), _x(1, 1001, t + 10.0, 35.0, "custom-call.5"),
            _x(1, 1002, t, 51.0, "jit_f(123)"),
            _x(701, 5, t, 3.0, "custom-call.5", hlo_op="custom-call.5"),
            {"ph": "C", "pid": 1, "ts": t, "name": "counter", "args": {"v": 1}},
        ]
    out = op_times(events, instructions, repeats=2, top=10)
    assert out["source"] == "device" and "note" not in out
    ops = {op["name"]: op for op in out["ops"]}
    assert [op["name"] for op in out["ops"]] == ["sm90_xmma_gemm_f32f32_tn", "loop_add_fusion_3", "MemcpyD2D"]
    gemm, fusion, copy = ops["sm90_xmma_gemm_f32f32_tn"], ops["loop_add_fusion_3"], ops["MemcpyD2D"]
    assert gemm["hlo_op"] == "custom-call.5" and gemm["kernels"] == 2 and gemm["calls_per_call"] == 2.0
    assert gemm["s_per_call"] == pytest.approx(35e-6) and gemm["hlo"].startswith("custom-call.5 = ")
    assert fusion["hlo_op"] == "loop_add_fusion.3" and fusion["calls_per_call"] == 1.0
    assert fusion["s_per_call"] == pytest.approx(10e-6)
    assert copy["hlo_op"] is None and copy["hlo"] is None and copy["s_per_call"] == pytest.approx(1e-6)
    assert out["traced_s_per_call"] == pytest.approx(46e-6) and out["other_s_per_call"] == pytest.approx(0.0)
    assert gemm["share"] == pytest.approx(35 / 46)
    assert out["busy_s_per_call"] == pytest.approx(45.999e-6)  # the union: the gemm's kernels overlap by 1 ns
    top1 = op_times(events, instructions, repeats=2, top=1)
    assert [op["name"] for op in top1["ops"]] == ["sm90_xmma_gemm_f32f32_tn"]
    assert top1["other_s_per_call"] == pytest.approx(11e-6)


def test_host_ops_count_their_leaves_on_every_thread_once():
    """A CPU trace: a ``while`` op event holds two body iterations on thread 1, the third runs on
    thread 2; host events around them (not instructions) and ``end:`` markers do not count."""
    hlo = ('ENTRY e {\n  %while.5 = f32[] while(%p), body=%b\n'
           '  %ynn_fusion = f32[] fusion(%p), metadata={op_name="jit(f)/while/body/Conv3x3_0/dot_general"}\n'
           '  %wrapped_tanh = f32[] fusion(%p), metadata={op_name="jit(f)/while/body/Conv3x3_0/tanh"}\n'
           '  %copy.1 = f32[] copy(%p)\n}\n')
    events = _meta(701, "/host:CPU", {1: "tf_XLAEigen", 2: "tf_XLAEigen", 3: "python"})
    events += [
        _x(701, 3, 0.0, 200.0, "PjitFunction(jit(f))"),
        _x(701, 1, 1.0, 2.0, "copy.1", hlo_op="copy.1"),
        _x(701, 1, 3.0, 100.0, "while.5", hlo_op="while.5"),
        _x(701, 1, 4.0, 40.0, "ynn_fusion", hlo_op="ynn_fusion"), _x(701, 1, 44.0, 0.5, "end: ynn_fusion"),
        _x(701, 1, 45.0, 5.0, "wrapped_tanh", hlo_op="wrapped_tanh"),
        _x(701, 1, 50.0, 40.0, "ynn_fusion", hlo_op="ynn_fusion"),
        _x(701, 1, 90.0, 5.0, "wrapped_tanh", hlo_op="wrapped_tanh"),
        _x(701, 2, 110.0, 40.0, "ynn_fusion", hlo_op="ynn_fusion"),
        _x(701, 2, 150.0, 5.0, "wrapped_tanh"),  # a name alone matches too
        _x(701, 2, 155.0, 0.3, "end: while.5"),
    ]
    out = op_times(events, hlo_instructions(hlo), repeats=1, top=1, scopes=("Conv3x3", "Dense"))
    assert [op["name"] for op in out["ops"]] == ["ynn_fusion"]
    assert out["ops"][0]["op_name"] == "jit(f)/while/body/Conv3x3_0/dot_general"
    # a scope's time is that of all its ops, listed or not
    assert out["scopes"]["Conv3x3"]["s_per_call"] == pytest.approx((3 * 40 + 3 * 5) * 1e-6)
    assert out["scopes"]["Conv3x3"]["share"] == pytest.approx(135 / 137) and out["scopes"]["Dense"]["share"] == 0.0
    out = op_times(events, hlo_instructions(hlo), repeats=1, top=10)
    assert out["source"] == "host" and out["scopes"] == {}
    assert {op["name"]: op["calls_per_call"] for op in out["ops"]} == {"ynn_fusion": 3, "wrapped_tanh": 3, "copy.1": 1}
    assert out["traced_s_per_call"] == pytest.approx((3 * 40 + 3 * 5 + 2) * 1e-6)
    assert out["ops"][0]["hlo"].startswith("%ynn_fusion = f32[] fusion(%p)") and out["ops"][2]["op_name"] is None


def test_no_events_of_the_program_give_no_ops_and_say_so():
    instructions = hlo_instructions(HLO)
    host_only = _meta(701, "/host:CPU", {3: "python"}) + [_x(701, 3, 0.0, 10.0, "PjitFunction(jit(f))"),
                                                          _x(701, 3, 1.0, 2.0, "ParseArguments")]
    for events in ([], host_only, [{"ph": "X", "name": "broken"}]):
        out = op_times(events, instructions, repeats=2, top=5)
        assert out["ops"] == [] and "no device events" in out["note"]
        assert out["traced_s_per_call"] == out["other_s_per_call"] == 0.0


def test_a_trace_that_cannot_start_gives_no_ops_and_says_why(tmp_path):
    a = np.ones((8, 8), np.float32)
    compiled = jax.jit(lambda a: a @ a).lower(a).compile()
    with jax.profiler.trace(str(tmp_path)):  # one profiler at a time
        out = kernel_times(compiled, a, repeats=2, top=3)
    assert out["ops"] == [] and "the trace failed (RuntimeError" in out["note"]
    with pytest.raises(ValueError, match="repeats must be at least 1"):
        kernel_times(compiled, a, repeats=0, top=3)


def test_kernels_of_a_cuda_graph_are_grouped_by_their_own_op_not_the_graph():
    """Under a CUDA graph (XLA's command buffers, the H100 trace of the update) every kernel's
    ``hlo_op`` is ``command_buffer_N``: a fusion's kernel still counts as its instruction, and a
    library kernel with no instruction of its own as its kernel name, not all as one op."""
    instructions = hlo_instructions(HLO)
    events = _meta(1, "/device:GPU:0", {14: "Stream #14(Memset,Compute)"})
    for call in range(2):
        t = 100.0 * call
        events += [_x(1, 14, t, 10.0, "loop_add_fusion_3", hlo_op="command_buffer_1"),
                   _x(1, 14, t + 10.0, 20.0, "nvjet_sm90_tss_128x160", hlo_op="command_buffer_1"),
                   _x(1, 14, t + 30.0, 4.0, "loop_add_fusion_3", hlo_op="command_buffer_1")]
    out = op_times(events, instructions, repeats=2, top=10)
    fusion, gemm = out["ops"][1], out["ops"][0]
    assert gemm["name"] == "nvjet_sm90_tss_128x160" and gemm["hlo_op"] is None and gemm["s_per_call"] == pytest.approx(20e-6)
    assert fusion["hlo_op"] == "loop_add_fusion.3" and fusion["calls_per_call"] == 2.0
    assert fusion["s_per_call"] == pytest.approx(14e-6) and fusion["hlo"].startswith("ROOT %loop_add_fusion.3 = ")
    assert len(out["ops"]) == 2


def test_the_command_line_reads_a_kept_trace_and_refuses_a_bad_file_in_one_line(tmp_path, capsys):
    """``python -m eval.perf.kernel_times TRACE``: the table of a trace file with the HLO beside it
    (``TRACE.hlo.txt``), each op with its instruction; a file that is not a trace is one line."""
    events = _meta(1, "/device:GPU:0", {14: "Stream #14(Memset,Compute)"})
    events += [_x(1, 14, 0.0, 10.0, "loop_add_fusion_3", hlo_op="command_buffer_1",
                  kernel_details="regs:16 grid:2,1,1 block:128,1,1"),
               _x(1, 14, 10.0, 30.0, "nvjet_gemm", hlo_op="command_buffer_1", kernel_details="regs:168 grid:2,66,1")]
    trace = tmp_path / "t.json.gz"
    with gzip.open(trace, "wt") as f:
        json.dump({"traceEvents": events}, f)
    (tmp_path / "t.json.gz.hlo.txt").write_text(HLO)
    out = kernel_main([str(trace), "--repeats", "1", "--json", str(tmp_path / "ops.json")])
    assert [(op["name"], op["hlo_op"], op["details"]) for op in out["ops"]] == [
        ("nvjet_gemm", None, "regs:168 grid:2,66,1"), ("loop_add_fusion_3", "loop_add_fusion.3", "regs:16 grid:2,1,1 block:128,1,1")]
    printed = capsys.readouterr().out
    assert "regs:168 grid:2,66,1" in printed and "ROOT %loop_add_fusion.3" in printed  # launch, else HLO
    assert json.loads((tmp_path / "ops.json").read_text())["traced_s_per_call"] == pytest.approx(40e-6)
    (tmp_path / "bad.json.gz").write_text("not gzip")
    with gzip.open(tmp_path / "not_json.json.gz", "wt") as f:
        f.write("not JSON")
    for bad in ("bad.json.gz", "not_json.json.gz"):
        with pytest.raises(SystemExit) as e:
            kernel_main([str(tmp_path / bad), "--repeats", "1"])
        err = capsys.readouterr().err
        assert e.value.code == 2 and err.count("\n") == 1 and bad in err, err
