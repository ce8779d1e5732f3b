"""Record one world of a policy's rollout as MCAP for Foxglove.

    python -m eval.export.record --policy policies/n2_flat --out rollout.mcap [--seconds 10]
        [--command VX VY WZ] [--set PATH=VALUE ...] [--seed 0] [--device cpu]

Open the file in Foxglove: the 3D panel shows the team walking: every body is a frame
(``/tf``, ``foxglove.FrameTransforms``: one transform per body, parent frame ``world``, child
frame the Newton body name such as ``robot0/base``) and ``/scene`` (``foxglove.SceneUpdate``,
written once) holds the collision primitives of each body (``eval.export.scene.primitives``:
boxes, spheres, cylinders; a capsule as a cylinder and two spheres), locked to its frame, and
the terrain as triangles; ``/velocity`` (``foxglove.SceneUpdate``, every step) draws the
commanded (green) and the actual (blue) payload xy velocity as arrows above the payload, as
the live viewer does. The Plot panel plots the other channels, one message per control
step (50 Hz) at the simulated time:

- ``/command``: commanded ``vx``, ``vy`` [m/s], ``wz`` [rad/s] (payload frame);
- ``/payload/velocity``: ``linear`` and ``angular`` payload velocity (payload frame);
- ``/payload/force``: net arm force on the payload [N] (world frame);
- ``/reward``: every weighted reward term of the step;
- ``/tracking``: the step's tracking ``score`` and ``done`` (the world's episode ended).

Messages are JSON with JSON schemas; chunks are LZ4-compressed (readers without zstandard
open it too). The environment is the policy's own, with episodes starting at t = 0.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from eval.export.replay import add_rollout_arguments, body_labels, open_rollout, replay
from eval.cli import parse, wrote
from eval.export.scene import ARMS_NOTE
from eval.provenance import command_line

WORLD_FRAME = "world"
TOPICS = ("/tf", "/scene", "/velocity", "/command", "/payload/velocity", "/payload/force", "/reward", "/tracking")
#: the Foxglove primitive lists an entity holds (all present, most empty)
ENTITY_LISTS = ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models")
ARROW_HEAD_M, ARROW_SHAFT_DIAMETER_M, ARROW_HEAD_DIAMETER_M = 0.08, 0.03, 0.08


def json_schema(title: str, example) -> dict:
    """The JSON schema of messages shaped like ``example`` (nested dicts, lists, numbers)."""

    def of(value):
        if isinstance(value, dict):
            return {"type": "object", "properties": {k: of(v) for k, v in value.items()}}
        if isinstance(value, list):
            return {"type": "array", "items": of(value[0]) if value else {}}
        if isinstance(value, bool):
            return {"type": "boolean"}
        if isinstance(value, int):
            return {"type": "integer"}
        if isinstance(value, float):
            return {"type": "number"}
        return {"type": "string"}

    return {"title": title, **of(example)}


def _num(x) -> float:
    return float(f"{x:.7g}")  # float32 values: more digits are noise and bloat the JSON


def _xyz(v) -> dict:
    return {"x": _num(v[0]), "y": _num(v[1]), "z": _num(v[2])}


def frame_transforms(time_ns: int, labels: list[str], poses: np.ndarray) -> dict:
    """A ``foxglove.FrameTransforms`` message: each body's pose in the world frame."""
    stamp = {"sec": time_ns // 10**9, "nsec": time_ns % 10**9}
    return {"transforms": [
        {"timestamp": stamp, "parent_frame_id": WORLD_FRAME, "child_frame_id": label,
         "translation": _xyz(pose[:3]),
         "rotation": {"x": _num(pose[3]), "y": _num(pose[4]), "z": _num(pose[5]), "w": _num(pose[6])}}
        for label, pose in zip(labels, poses)]}


def _pose(pose) -> dict:
    return {"position": _xyz(pose[:3]),
            "orientation": {"x": _num(pose[3]), "y": _num(pose[4]), "z": _num(pose[5]), "w": _num(pose[6])}}


def _color(rgb, a: float = 1.0) -> dict:
    return {"r": _num(rgb[0]), "g": _num(rgb[1]), "b": _num(rgb[2]), "a": a}


def primitive_shapes(p) -> dict:
    """``{list name: [Foxglove primitive]}`` of one ``eval.export.scene.Primitive`` in its body's
    frame (a capsule: a cylinder and its two end spheres)."""
    from eval.export.scene import compose

    color = _color(p.color)
    if p.kind == "box":
        return {"cubes": [{"pose": _pose(p.pose), "size": _xyz([2 * s for s in p.size]), "color": color}]}
    if p.kind == "sphere":
        return {"spheres": [{"pose": _pose(p.pose), "size": _xyz([2 * p.size[0]] * 3), "color": color}]}
    r, h = p.size
    out = {"cylinders": [{"pose": _pose(p.pose), "size": _xyz([2 * r, 2 * r, 2 * h]), "bottom_scale": 1.0,
                          "top_scale": 1.0, "color": color}]}
    if p.kind == "capsule":
        ends = [compose(p.pose, np.array([0.0, 0.0, z, 0.0, 0.0, 0.0, 1.0])) for z in (-h, h)]
        out["spheres"] = [{"pose": _pose(e), "size": _xyz([2 * r] * 3), "color": color} for e in ends]
    return out


def entity(time_ns: int, frame_id: str, entity_id: str, shapes: dict) -> dict:
    """A ``foxglove.SceneEntity`` locked to ``frame_id`` that stays until replaced."""
    stamp = {"sec": time_ns // 10**9, "nsec": time_ns % 10**9}
    return {"timestamp": stamp, "frame_id": frame_id, "id": entity_id, "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": True, "metadata": [], **{k: shapes.get(k, []) for k in ENTITY_LISTS}}


def scene_update(time_ns: int, env, max_cells: int = 100) -> dict:
    """A ``foxglove.SceneUpdate``: one entity per body (frame: its ``/tf`` child frame) with
    its primitives (``eval.export.scene.primitives``) and the terrain in the world frame."""
    from eval.export.scene import COLORS, primitives, terrain_mesh

    labels = body_labels(env)
    by_body: dict[int, dict] = {}
    for p in primitives(env):
        shapes = by_body.setdefault(p.body, {})
        for k, v in primitive_shapes(p).items():
            shapes.setdefault(k, []).extend(v)
    vertices, triangles = terrain_mesh(env.sim.terrain, max_cells)
    terrain = {"triangles": [{"pose": _pose([0, 0, 0, 0, 0, 0, 1]), "points": [_xyz(v) for v in vertices],
                              "color": _color(COLORS["terrain"]), "colors": [],
                              "indices": [int(i) for i in triangles.ravel()]}]}
    return {"deletions": [], "entities": [entity(time_ns, labels[b], labels[b], shapes) for b, shapes in
                                          sorted(by_body.items())] + [entity(time_ns, WORLD_FRAME, "terrain", terrain)]}


def velocity_update(time_ns: int, payload_pose: np.ndarray, info: dict) -> dict:
    """A ``foxglove.SceneUpdate`` replacing the ``velocity`` entity: the two arrows of
    ``eval.export.scene.velocity_arrows`` (a Foxglove arrow points along its pose's x axis; its
    length is the shaft's plus the head's)."""
    from eval.export.scene import ARROW_COLORS, turn_onto, velocity_arrows

    arrows = []
    for (start, end), rgb in zip(velocity_arrows(payload_pose, info).astype(np.float64), ARROW_COLORS):
        length = float(np.linalg.norm(end - start))
        q = turn_onto(np.array([1.0, 0.0, 0.0]), (end - start) / length) if length > 1e-9 else np.r_[0.0, 0, 0, 1]
        head = min(ARROW_HEAD_M, length)
        arrows.append({"pose": _pose(np.r_[start, q]), "shaft_length": _num(length - head),
                       "shaft_diameter": ARROW_SHAFT_DIAMETER_M, "head_length": _num(head),
                       "head_diameter": ARROW_HEAD_DIAMETER_M, "color": _color(rgb)})
    return {"deletions": [], "entities": [entity(time_ns, WORLD_FRAME, "velocity", {"arrows": arrows})]}


def step_messages(time_ns: int, info: dict, labels: list[str], poses: np.ndarray) -> dict:
    """``{topic: (schema name, message)}`` of one control step (world 0's ``info``)."""
    cmd = info["command"]
    return {
        "/tf": ("foxglove.FrameTransforms", frame_transforms(time_ns, labels, poses)),
        "/velocity": ("foxglove.SceneUpdate", velocity_update(time_ns, poses[labels.index("payload")], info)),
        "/command": ("newtoncarry.Command", {"vx": _num(cmd[0]), "vy": _num(cmd[1]), "wz": _num(cmd[2])}),
        "/payload/velocity": ("newtoncarry.PayloadVelocity",
                              {"linear": _xyz(info["payload_lin_vel"]), "angular": _xyz(info["payload_ang_vel"])}),
        "/payload/force": ("newtoncarry.Force", _xyz(info["payload_force"])),
        "/reward": ("newtoncarry.RewardTerms",
                    {k.removeprefix("reward/"): _num(v) for k, v in sorted(info.items()) if k.startswith("reward/")}),
        "/tracking": ("newtoncarry.Tracking", {"score": _num(info["tracking"]), "done": bool(info["done"])}),
    }


class McapJsonWriter:
    """JSON messages into an MCAP file; a topic's schema and channel are registered from its
    first message."""

    def __init__(self, stream, metadata: dict[str, str]):
        from mcap.writer import CompressionType, Writer

        self._writer = Writer(stream, compression=CompressionType.LZ4)
        self._writer.start(profile="", library="newtoncarry eval.export.record")
        self._writer.add_metadata("rollout", metadata)
        self._channels: dict[str, int] = {}
        self._sequence = 0

    def write(self, topic: str, schema_name: str, message: dict, time_ns: int) -> None:
        if topic not in self._channels:
            schema = json.dumps(json_schema(schema_name, message)).encode()
            schema_id = self._writer.register_schema(schema_name, "jsonschema", schema)
            self._channels[topic] = self._writer.register_channel(topic, "json", schema_id)
        self._sequence += 1
        self._writer.add_message(self._channels[topic], time_ns, json.dumps(message).encode(), time_ns,
                                 self._sequence)

    def finish(self) -> None:
        self._writer.finish()


def record(policy, env, path: str, steps: int, command=None, seed: int = 0, progress: bool = True,
           metadata: dict | None = None) -> str:
    """Write ``steps`` control steps of world 0 to the MCAP file ``path``."""
    labels = body_labels(env)
    with open(path, "wb") as f:
        writer = McapJsonWriter(f, {"policy": policy.directory, "robots": str(env.num_robots),
                                    "dt": str(env.dt), "note": ARMS_NOTE, **(metadata or {})})

        def on_step(t, info, poses):
            time_ns = int(round((t + 1) * env.dt * 1e9))
            if t == 0:  # the bodies' entities follow their /tf frames from here on
                writer.write("/scene", "foxglove.SceneUpdate", scene_update(time_ns, env), time_ns)
            for topic, (schema, message) in step_messages(time_ns, info, labels, poses).items():
                writer.write(topic, schema, message, time_ns)

        replay(policy, env, steps, on_step, command, seed, desc="record", progress=progress)
        writer.finish()
    return path


def main(argv=None) -> str:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_rollout_arguments(p, seconds=10.0, out="rollout.mcap", out_help="MCAP file to write")
    args = parse(p, "eval.export.record", argv)
    policy, env, steps = open_rollout(args)
    cli = command_line("eval.export.record", argv)
    record(policy, env, args.out, steps, args.command, args.seed, metadata={"cli": cli})
    wrote(f"{args.out} ({steps} steps, {len(body_labels(env))} bodies)")
    return args.out


if __name__ == "__main__":
    main()
