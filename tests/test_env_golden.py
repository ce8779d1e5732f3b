"""The env's outputs over 40 steps with resets, bit for bit against digests recorded on the code
before a refactor: code moved around must not change what ``reset`` and ``step`` return.

The run is ``eval.diagnose.env_golden``'s (rough terrain, 4 worlds, fixed random actions, 0.3 s
episodes) for N = 2. The digests hold for one software stack and CPU (XLA's CPU code depends on
both), so the test skips where either differs from the recorded one.
``NEWTONCARRY_WRITE_GOLDEN=1`` re-records them (on the reference code) instead of comparing.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
import platform

import pytest

from eval.diagnose.env_golden import run

GOLDEN = os.path.join(os.path.dirname(os.path.abspath(__file__)), "golden", "env_rough_n2_w4.json")
PACKAGES = ("jax", "jaxlib", "warp-lang", "newton", "mujoco-warp", "mujoco", "numpy")


def stack() -> dict:
    """What the digests depend on besides the code: package versions and the CPU."""
    cpu = platform.processor()
    if os.path.exists("/proc/cpuinfo"):
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    # as a set: under xdist the workers inherit conftest's flags and conftest appends them again
    flags = " ".join(sorted(set(os.environ.get("XLA_FLAGS", "").split())))
    return {"packages": versions, "cpu": cpu, "xla_flags": flags}


def digests(arrays: dict) -> dict[str, str]:
    """``{"n2/<step>": digest}``: per step (``reset``, 0, 1, ...), a digest of the names, dtypes,
    shapes and bytes of all its arrays."""
    groups = {}
    for key in sorted(arrays):
        a = arrays[key]
        h = groups.setdefault("/".join(key.split("/")[:2]), hashlib.sha256())
        h.update(f"{key}|{a.dtype}|{a.shape}|".encode())
        h.update(a.tobytes())
    return {group: h.hexdigest()[:20] for group, h in groups.items()}


@pytest.mark.slow
def test_the_env_returns_the_recorded_arrays_bit_for_bit():
    if os.environ.get("NEWTONCARRY_WRITE_GOLDEN") == "1":
        os.makedirs(os.path.dirname(GOLDEN), exist_ok=True)
        with open(GOLDEN, "w") as f:
            json.dump({"stack": stack(), "digests": digests(run(2))}, f, indent=1)
        pytest.skip(f"recorded {GOLDEN}")
    with open(GOLDEN) as f:
        recorded = json.load(f)
    if recorded["stack"] != stack():
        pytest.skip(f"the digests were recorded on another stack or CPU: {recorded['stack']}")
    got = digests(run(2))
    assert got.keys() == recorded["digests"].keys()
    changed = [key for key, value in recorded["digests"].items() if got[key] != value]
    assert not changed, f"{len(changed)} steps' outputs changed, first: {changed[:6]}"
