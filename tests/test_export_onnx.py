"""eval.export.onnx: the ONNX actor, run by onnxruntime on raw observations, acts as the JAX actor."""

from __future__ import annotations

import numpy as np
import onnxruntime
import pytest

from algos.policy_file import load_policy
import eval.export.onnx as export_onnx
from tests.conftest import write_tiny_policy


def random_observations(policy, batch: int, seed: int = 0) -> dict:
    """Raw observations around the normalizer's data, some beyond its clip."""
    rng = np.random.default_rng(seed)
    return {k: (4.0 * rng.normal(size=(batch, *shape)) + 0.5).astype(np.float32)
            for k, shape in policy.meta["env"]["obs_shapes"].items()}


FLOAT32 = {"matmul_dtype": "float32", "cnn_dtype": "float32"}
"""The shipped policies' numerics (saved before the bf16 defaults); the ONNX graph is float32."""


def assert_onnx_acts_as_jax(policy, path, atol=1e-4):
    session = onnxruntime.InferenceSession(path, providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["proprio", "height_scan"]
    assert [o.name for o in session.get_outputs()] == ["action"]
    act = policy.actor(deterministic=True)
    for batch in (1, 9):
        obs = random_observations(policy, batch, seed=batch)
        (action,) = session.run(["action"], obs)
        expected = np.asarray(act(obs))
        assert action.shape == expected.shape == (batch, 16 * policy.num_robots)
        assert np.abs(expected).max() > 0.1  # a real test: the actions are not ~0
        np.testing.assert_allclose(action, expected, atol=atol, rtol=0)


def test_cli_export_matches_the_jax_actor(tmp_path):
    directory = write_tiny_policy(tmp_path / "f32", **FLOAT32)
    path = export_onnx.main(["--policy", directory, "--out", str(tmp_path / "policy.onnx")])
    assert_onnx_acts_as_jax(load_policy(directory), path)


def test_a_bf16_policy_exports_to_float32_within_bf16_rounding(tiny_policy_dir, tmp_path):
    """Today's defaults take bf16 matmul operands; the float32 graph is the exact product, so it
    differs from JAX by bf16's rounding (8 bits of mantissa), not more."""
    path = export_onnx.main(["--policy", tiny_policy_dir, "--out", str(tmp_path / "policy.onnx")])
    assert_onnx_acts_as_jax(load_policy(tiny_policy_dir), path, atol=0.05)


def test_shared_encoder_and_normalized_height_scan_match_the_jax_actor(tmp_path):
    directory = write_tiny_policy(tmp_path / "shared", robots=3, seed=1, encoder_mode="shared",
                                  normalize_keys=("proprio", "height_scan"), **FLOAT32)
    policy = load_policy(directory)
    path = str(tmp_path / "policy.onnx")
    import onnx

    onnx.save(export_onnx.actor_model(policy), path)
    assert_onnx_acts_as_jax(policy, path)


def test_missing_policy_folder_is_one_line(tmp_path):
    with pytest.raises(SystemExit, match=r"^eval.export.onnx: no policy folder"):
        export_onnx.main(["--policy", str(tmp_path / "nope")])
