"""The graph-capture probe (issue 3): each variant runs in its own process and reports, rather
than raises, whether the team step survives that capture mode."""

from __future__ import annotations

import json

import eval.perf.graph_capture as graph_capture


def test_probe_reports_runs_and_failures_per_variant(tmp_path):
    path = tmp_path / "g.json"
    graph_capture.main(["--device", "cpu", "--robots", "2", "--worlds", "2", "--steps", "2", "--repeats", "1",
                        "--variants", "warp_staged", "jax", "--timeout", "300", "--json", str(path)])
    out = json.loads(path.read_text())
    assert out["robots"] == 2 and out["worlds"] == 2 and "warp" in out["versions"]
    jax_mode, staged = out["variants"]["jax"], out["variants"]["warp_staged"]
    assert jax_mode["ran"] and jax_mode["ms_per_control_step"] > 0
    # MuJoCo Warp allocates scratch arrays inside every step: what keeps it out of XLA's graphs on CUDA.
    assert jax_mode["warp_allocations_per_control_step"]["arrays"] > 0
    assert jax_mode["python_body_calls_in_warmup"] >= 1
    # Warp's staged graphs exist only for CUDA; the probe records the failure instead of crashing.
    assert not staged["ran"] and "not supported" in staged["error"]
