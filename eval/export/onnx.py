"""Export a policy's deterministic actor to ONNX: raw observations in, action mean out.

    python -m eval.export.onnx --policy policies/n2_flat --out policy.onnx [--opset 17]

The model takes the observations as the environment gives them, ``proprio`` ``[B, 6 + 58 N]``
and ``height_scan`` ``[B, N, 24, 12]`` (float32, any batch size B), and returns ``action``
``[B, 16 N]``: the Gaussian mean, what ``Policy.actor(deterministic=True)`` returns (the
environment clips it). The observation normalizer is part of the graph.

The graph is written with ``onnx.helper`` from the Flax parameters (jax2onnx 0.17 cannot
convert the per-robot encoders: its ``linen.Dense`` rule has no batching rule under
``nn.vmap``): normalizer ``clip((x - mean) / std)``, the 3x3 "SAME" convolutions of all robots
as one grouped ``Conv`` each (group r holds robot r's kernels; a shared encoder is repeated
per robot), the latent ``Dense`` as one batched ``MatMul`` over the robots, the ELU MLP and
the mean head (``algos/networks.py``). A policy trained with bf16 matmuls or CNNs
(``network.matmul_dtype`` / ``cnn_dtype``) exports as this float32 graph of its float32 parameters.
"""

from __future__ import annotations

import argparse
import inspect
import sys

import numpy as np

OUTPUT = "action"


class _Graph:
    """Nodes and constants of an ONNX graph being built, each output with a fresh name."""

    def __init__(self):
        self.nodes, self.initializers, self._count = [], [], 0

    def _name(self, prefix: str) -> str:
        self._count += 1
        return f"{prefix}_{self._count}"

    def const(self, value, dtype=np.float32) -> str:
        from onnx import numpy_helper

        name = self._name("const")
        self.initializers.append(numpy_helper.from_array(np.asarray(value, dtype), name))
        return name

    def op(self, op_type: str, *inputs: str, output: str | None = None, **attrs) -> str:
        from onnx import helper

        out = output or self._name(op_type.lower())
        self.nodes.append(helper.make_node(op_type, list(inputs), [out], **attrs))
        return out

    def dense(self, x: str, layer: dict, output: str | None = None) -> str:
        return self.op("Gemm", x, self.const(layer["kernel"]), self.const(layer["bias"]), output=output)


def _normalized(g: _Graph, x: str, stats, clip: float) -> str:
    """``algos.normalizer.normalize`` of one observation (the identity before any data)."""
    from algos.normalizer import normalize, variance

    eps = inspect.signature(normalize).parameters["eps"].default
    seen = float(stats.count) > 0
    mean = np.asarray(stats.mean) if seen else np.zeros(np.shape(stats.mean))
    var = np.asarray(variance(stats)) if seen else np.ones(np.shape(stats.mean))
    scaled = g.op("Div", g.op("Sub", x, g.const(mean)), g.const(np.sqrt(var + eps)))
    return g.op("Clip", scaled, g.const(-clip), g.const(clip))


def _robot_encoders(g: _Graph, scans: str, encoders: dict, num_robots: int) -> str:
    """``[B, N, H, W]`` scans -> ``[B, N * latent]`` (robot-major), as ``ScanEncoders``."""
    N = num_robots
    per_robot = encoders.get("per_robot")
    if per_robot is None:  # shared: the same parameters for every robot
        per_robot = {layer: {k: np.broadcast_to(v, (N, *np.shape(v))) for k, v in p.items()}
                     for layer, p in encoders["shared"].items()}
    x = scans  # NCHW with the robots as channels
    for layer, stride in (("Conv3x3_0", 1), ("Conv3x3_1", 2)):
        kernel, bias = np.asarray(per_robot[layer]["kernel"]), np.asarray(per_robot[layer]["bias"])
        _, kh, kw, cin, cout = kernel.shape  # [N, 3, 3, Cin, Cout] (HWIO per robot)
        oihw = kernel.transpose(0, 4, 3, 1, 2).reshape(N * cout, cin, kh, kw)
        # SAME_UPPER is XLA's "SAME": the odd pixel of padding goes to the end
        x = g.op("Relu", g.op("Conv", x, g.const(oihw), g.const(bias.reshape(-1)), group=N, strides=[stride] * 2,
                              kernel_shape=[kh, kw], auto_pad="SAME_UPPER"))
    dense = per_robot["Dense_0"]
    kernel = np.asarray(dense["kernel"])  # [N, H' W' C, latent], inputs flattened (h, w, c)
    channels, latent = np.shape(per_robot["Conv3x3_1"]["kernel"])[-1], kernel.shape[-1]
    x = g.op("Reshape", x, g.const([0, N, channels, -1], np.int64))  # [B, N, C, H' W']
    x = g.op("Transpose", x, perm=[1, 0, 3, 2])  # [N, B, H' W', C]
    x = g.op("Reshape", x, g.const([N, -1, kernel.shape[1]], np.int64))
    x = g.op("Relu", g.op("Add", g.op("MatMul", x, g.const(kernel)),
                          g.const(np.asarray(dense["bias"])[:, None, :])))  # [N, B, latent]
    x = g.op("Transpose", x, perm=[1, 0, 2])
    return g.op("Reshape", x, g.const([0, N * latent], np.int64))


def actor_model(policy, opset: int = 17):
    """The ONNX ``ModelProto`` of ``policy``'s deterministic actor (see the module docstring)."""
    import jax
    import onnx
    from onnx import TensorProto, helper

    config, N = policy.config, policy.num_robots
    if config.network.policy_arch != "per_robot":
        raise ValueError(f"ONNX export is built for the per_robot network; this policy is "
                         f"{config.network.policy_arch!r}")
    shapes = policy.meta["env"]["obs_shapes"]
    actor = jax.tree.map(np.asarray, jax.device_get(policy.params["actor"]))
    g = _Graph()
    x = {"proprio": "proprio", "height_scan": "height_scan"}
    if config.normalize_obs:
        for key, stats in jax.device_get(policy.normalizer).items():
            x[key] = _normalized(g, x[key], stats, config.obs_clip)
    trunk = actor["Trunk_0"]
    h = g.op("Concat", x["proprio"], _robot_encoders(g, x["height_scan"], trunk["ScanEncoders_0"], N), axis=1)
    for i in range(len(config.network.hidden_sizes)):
        h = g.op("Elu", g.dense(h, trunk[f"Dense_{i}"]), alpha=1.0)
    g.dense(h, actor["Dense_0"], output=OUTPUT)

    inputs = [helper.make_tensor_value_info(k, TensorProto.FLOAT, ["batch", *shapes[k]]) for k in x]
    outputs = [helper.make_tensor_value_info(OUTPUT, TensorProto.FLOAT, ["batch", 16 * N])]
    graph = helper.make_graph(g.nodes, "newtoncarry_actor", inputs, outputs, g.initializers)
    opsets = [helper.make_opsetid("", opset)]
    model = helper.make_model(graph, opset_imports=opsets, producer_name="newtoncarry",
                              ir_version=helper.find_min_ir_version_for(opsets))
    helper.set_model_props(model, {"num_robots": str(N), "policy": policy.directory,
                                   "output": "deterministic action mean (the env clips it)"})
    onnx.checker.check_model(model, full_check=True)
    return model


def main(argv=None) -> str:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", required=True, help="policy folder (policies/<name>, or a run's policy/)")
    p.add_argument("--out", default="policy.onnx", help="ONNX file to write")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset (13 or newer)")
    args = p.parse_args(argv)

    import onnx

    from algos.policy_file import PolicyFileError, load_policy

    if args.opset < 13:
        raise SystemExit(f"eval.export.onnx: --opset must be 13 or newer, got {args.opset}")
    try:
        model = actor_model(load_policy(args.policy), args.opset)
    except (PolicyFileError, ValueError) as e:
        raise SystemExit(f"eval.export.onnx: {e}") from None
    onnx.save(model, args.out)
    shapes = ", ".join(f"{i.name} [B, {', '.join(str(d.dim_value) for d in i.type.tensor_type.shape.dim[1:])}]"
                       for i in model.graph.input)
    actions = model.graph.output[0].type.tensor_type.shape.dim[1].dim_value
    print(f"wrote {args.out}: {shapes} -> {OUTPUT} [B, {actions}]", file=sys.stderr)
    return args.out


if __name__ == "__main__":
    main()
