"""Export a policy's deterministic actor to ONNX: raw observations in, action mean out.

    python -m eval.export.onnx --policy policies/n2_flat --out policy.onnx [--opset 17] [--robots N]

Every architecture exports. The paper's network (``per_robot``) takes the observations as the environment gives them, ``proprio`` ``[B, 6 + 58 N]``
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

The team-size-agnostic networks (``algos/set_networks.py``) are converted by jax2onnx from the
JAX function itself (normalizer included), one file per team size (jax2onnx 0.17's ``jnp.tile``
rule fails on a symbolic N): inputs ``payload`` ``[B, 6]``, ``robots`` ``[B, N, 58]``,
``robot_anchor`` ``[B, N, 3]``, ``height_scan`` ``[B, N, 24, 12]``, every robot present (the
mask is all true, as in a team of one size). The set policy exports for ``--robots N`` (2..6,
default its first team size); the decentralized one as one robot's actor (N = 1: its own 58
values, anchor and scan, and the 6 shared ones), which :class:`OnnxActor` runs for every robot
of a team (the team wrapper). Each file records its policy's parameter digest, so that
:class:`OnnxActor` refuses a file of another policy in one line.
"""

from __future__ import annotations

import argparse
import hashlib
import inspect
import os
import sys

import numpy as np

OUTPUT = "action"
SET_INPUTS = ("payload", "robots", "robot_anchor", "height_scan")
#: the decentralized actor's export: one robot (the team wrapper runs it for each)
ONE_ROBOT = 1


def policy_digest(policy) -> str:
    """The first 16 hex digits of the SHA-256 of the policy's parameter file."""
    from algos.policy_file import PARAMS_FILE

    with open(os.path.join(policy.directory, PARAMS_FILE), "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()[:16]


def export_robots(policy, num_robots: int | None = None) -> int:
    """The team size an export of ``policy`` is for (``ValueError`` for one it cannot act for)."""
    from newtoncarry.config import MAX_ROBOTS, MIN_ROBOTS

    arch = policy.config.network.policy_arch
    if arch == "decentralized":
        return ONE_ROBOT
    if arch == "per_robot":
        if num_robots not in (None, policy.num_robots):
            raise ValueError(f"{policy.directory} is a policy for N = {policy.num_robots} robots, not {num_robots}")
        return policy.num_robots
    n = policy.team_sizes[0] if num_robots is None else num_robots
    if not MIN_ROBOTS <= n <= MAX_ROBOTS:
        raise ValueError(f"a set policy acts for N = {MIN_ROBOTS}..{MAX_ROBOTS} robots, not {n}")
    return n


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


def actor_model(policy, opset: int = 17, num_robots: int | None = None):
    """The ONNX ``ModelProto`` of ``policy``'s deterministic actor (see the module docstring)."""
    from onnx import helper

    N = export_robots(policy, num_robots)
    model = _per_robot_model(policy, opset) if policy.config.network.policy_arch == "per_robot" \
        else _team_model(policy, N, opset)
    helper.set_model_props(model, {"num_robots": str(N), "policy": policy.directory,
                                   "policy_arch": policy.config.network.policy_arch,
                                   "policy_digest": policy_digest(policy),
                                   "output": "deterministic action mean (the env clips it)"})
    return model


def _team_model(policy, num_robots: int, opset: int):
    """The set or decentralized actor at ``num_robots``, converted by jax2onnx."""
    import jax2onnx
    import onnx

    from algos import ppo

    act = ppo.make_policy(policy.config, policy.networks, True)

    def actor(payload, robots, robot_anchor, height_scan):
        obs = {"payload": payload, "robots": robots, "robot_anchor": robot_anchor, "height_scan": height_scan}
        return act(policy.params, policy.normalizer, obs, None)

    from newtoncarry.mdp.observations import observation_shapes

    shapes = observation_shapes(num_robots)
    model = jax2onnx.to_onnx(actor, [("B", *shapes[k]) for k in SET_INPUTS], opset=max(opset, 17),
                             input_names=list(SET_INPUTS), output_names=[OUTPUT], model_name="newtoncarry_actor")
    onnx.checker.check_model(model)
    return model


def _per_robot_model(policy, opset: int):
    """The paper's network as the hand-built graph of the module docstring."""
    import jax
    import onnx
    from onnx import TensorProto, helper

    config, N = policy.config, policy.num_robots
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
    onnx.checker.check_model(model, full_check=True)
    return model


class OnnxActor:
    """An exported actor in onnxruntime for a team of ``num_robots``: ``actor(obs) -> [B, 16 N]``
    from the environment's observations (numpy). A decentralized policy's one-robot file runs
    once per robot, on that robot's inputs and the shared ones (the team wrapper). A file that is
    not ONNX, is another policy's or for another team size is a ``ValueError`` of one line."""

    def __init__(self, path: str, policy, num_robots: int):
        import onnx
        import onnxruntime as ort

        try:
            model = onnx.load(path)
        except Exception as e:  # a missing or corrupt file means the same to a user
            raise ValueError(f"{path} is not a readable ONNX file ({type(e).__name__})") from None
        props = {p.key: p.value for p in model.metadata_props}
        if props.get("policy_digest") != policy_digest(policy):
            raise ValueError(f"{path} was not exported from {policy.directory} (its parameters differ); "
                             f"export it with python -m eval.export.onnx --policy {policy.directory}")
        self.one_robot = props.get("policy_arch") == "decentralized"
        n = int(props.get("num_robots", -1))
        if not self.one_robot and n != num_robots:
            raise ValueError(f"{path} is the actor for N = {n} robots; this team has {num_robots}")
        self.num_robots = num_robots
        self.session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
        self.inputs = [i.name for i in self.session.get_inputs()]

    def __call__(self, obs: dict) -> np.ndarray:
        feed = {k: np.asarray(obs[k], np.float32) for k in self.inputs}
        if not self.one_robot:
            return self.session.run([OUTPUT], feed)[0]
        B, N = feed["robots"].shape[:2]
        per_robot = {k: v.reshape(B * N, 1, *v.shape[2:]) for k, v in feed.items() if k != "payload"}
        action = self.session.run([OUTPUT], per_robot | {"payload": np.repeat(feed["payload"], N, axis=0)})[0]
        return action.reshape(B, N * action.shape[-1])


def max_abs_diff(policy, actor: OnnxActor, obs: dict) -> float:
    """Largest difference between the ONNX actor's and JAX's actions on ``obs`` (batched numpy)."""
    import jax

    jax_action = np.asarray(jax.device_get(policy.actor(deterministic=True)(obs)))
    return float(np.max(np.abs(actor(obs) - jax_action)))


def main(argv=None) -> str:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", required=True, help="policy folder (policies/<name>, or a run's policy/)")
    p.add_argument("--out", default="policy.onnx", help="ONNX file to write")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset (13 or newer; 17 or newer for set policies)")
    p.add_argument("--robots", type=int, default=None,
                   help="team size of a set policy's file (default: its first training size)")
    args = p.parse_args(argv)

    import onnx

    from algos.policy_file import PolicyFileError, load_policy

    if args.opset < 13:
        raise SystemExit(f"eval.export.onnx: --opset must be 13 or newer, got {args.opset}")
    try:
        model = actor_model(load_policy(args.policy), args.opset, args.robots)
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
