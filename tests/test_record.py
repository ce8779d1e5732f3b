"""eval.export.record: an MCAP file that Foxglove reads (channels, schemas, one message per step)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader

import eval.export.record as record

STEPS = 12


def test_mcap_holds_one_message_per_step_on_every_channel(tiny_policy, tiny_env, tmp_path):
    path = record.record(tiny_policy, tiny_env, str(tmp_path / "rollout.mcap"), STEPS, command=[0.3, 0.0, 0.1],
                         progress=False)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        assert sorted(channels) == sorted(record.TOPICS)
        counts = summary.statistics.channel_message_counts
        # one message per step on every channel, but the scene's geometry, written once
        assert {topic: counts[c.id] for topic, c in channels.items()} == {
            topic: 1 if topic == "/scene" else STEPS for topic in record.TOPICS}
        schemas = {topic: summary.schemas[c.schema_id] for topic, c in channels.items()}
        assert schemas["/tf"].name == "foxglove.FrameTransforms"
        assert all(s.encoding == "jsonschema" and c.message_encoding == "json"
                   for s, c in zip(schemas.values(), channels.values()))
        assert [chunk.compression for chunk in summary.chunk_indexes] == ["lz4"] * len(summary.chunk_indexes)
        messages = {}
        for _, channel, message in reader.iter_messages():
            messages.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))

    labels = [t["child_frame_id"] for t in messages["/tf"][0][1]["transforms"]]
    assert len(labels) == tiny_env.sim.layout.bodies_per_world and "payload" in labels and "robot1/base" in labels
    times = [time for time, _ in messages["/tf"]]
    assert times == [round((t + 1) * tiny_env.dt * 1e9) for t in range(STEPS)]
    first, last = messages["/tf"][0][1]["transforms"], messages["/tf"][-1][1]["transforms"]
    assert {t["parent_frame_id"] for t in first} == {"world"}
    q = first[0]["rotation"]
    assert q["x"] ** 2 + q["y"] ** 2 + q["z"] ** 2 + q["w"] ** 2 == pytest.approx(1.0, abs=1e-5)
    moved = max(abs(a["translation"][k] - b["translation"][k]) for a, b in zip(first, last) for k in "xyz")
    assert moved > 1e-3  # the bodies' poses are the simulated ones, step by step
    assert messages["/command"][0][1] == pytest.approx({"vx": 0.3, "vy": 0.0, "wz": 0.1})
    assert set(messages["/reward"][0][1]) == set(tiny_env.reward_names)
    assert set(messages["/payload/velocity"][0][1]) == {"linear", "angular"}
    assert messages["/payload/force"][0][1]["z"] > 0  # the arms hold the payload up
    # the velocity arrows: from above the payload, as long as the command's and the payload's xy
    # speed, the command's along the payload's x axis (the command is straight ahead)
    from eval.export.scene import ARROW_HEIGHT
    from newtoncarry.frames import quat_rotate

    def along(q):  # the unit x axis turned by q
        return quat_rotate(np.array([q[k] for k in "xyzw"]), np.array([1.0, 0.0, 0.0]), np)

    steps = zip(messages["/tf"], messages["/velocity"], messages["/payload/velocity"])
    for (_, tf), (_, update), (_, velocity) in steps:
        payload = next(t for t in tf["transforms"] if t["child_frame_id"] == "payload")
        command, actual = update["entities"][0]["arrows"]
        start = [payload["translation"][k] + (ARROW_HEIGHT if k == "z" else 0.0) for k in "xyz"]
        for arrow in (command, actual):
            assert [arrow["pose"]["position"][k] for k in "xyz"] == pytest.approx(start, abs=1e-5)
        assert command["shaft_length"] + command["head_length"] == pytest.approx(0.3, abs=1e-5)
        speed = (velocity["linear"]["x"] ** 2 + velocity["linear"]["y"] ** 2) ** 0.5
        assert actual["shaft_length"] + actual["head_length"] == pytest.approx(speed, abs=1e-4)
        assert along(command["pose"]["orientation"]) == pytest.approx(along(payload["rotation"]), abs=1e-4)
    assert update["entities"][0]["frame_id"] == "world"


def test_missing_policy_folder_is_one_line(tmp_path):
    with pytest.raises(SystemExit, match=r"^eval.export.record: no policy folder"):
        record.main(["--policy", str(tmp_path / "nope"), "--out", str(tmp_path / "x.mcap")])


def test_bad_set_is_one_line(tiny_policy_dir):
    with pytest.raises(SystemExit, match=r"^--set takes PATH=VALUE"):
        record.main(["--policy", tiny_policy_dir, "--set", "rewards.tracking_sigma"])
    with pytest.raises(SystemExit, match=r"^eval.export.record: RewardConfig has no field 'nope'"):
        record.main(["--policy", tiny_policy_dir, "--set", "rewards.nope=1"])


def test_scene_update_lists_every_robots_primitives_on_their_frames(tiny_policy, tiny_env, tmp_path):
    from eval.export.scene import primitives

    path = record.record(tiny_policy, tiny_env, str(tmp_path / "scene.mcap"), 2, command=[0.3, 0.0, 0.0],
                         progress=False)
    with open(path, "rb") as f:
        reader = make_reader(f)
        scene = [(s.name, json.loads(m.data)) for s, _, m in reader.iter_messages(topics=["/scene"])]
    with open(path, "rb") as f:
        frames = {t["child_frame_id"] for _, _, m in make_reader(f).iter_messages(topics=["/tf"])
                  for t in json.loads(m.data)["transforms"]}
    assert len(scene) == 1 and scene[0][0] == "foxglove.SceneUpdate"
    entities = {e["id"]: e for e in scene[0][1]["entities"]}
    terrain = entities.pop("terrain")
    assert terrain["frame_id"] == "world" and len(terrain["triangles"][0]["indices"]) % 3 == 0
    assert all(e["frame_id"] == name and e["frame_locked"] for name, e in entities.items())
    assert set(entities) <= frames  # every entity rides on a /tf frame
    labels = tiny_env.sim.body_labels()
    expected: dict[str, dict[str, int]] = {}
    for p in primitives(tiny_env):  # a capsule is drawn as a cylinder and two spheres
        counts = expected.setdefault(labels[p.body], {"cubes": 0, "spheres": 0, "cylinders": 0})
        for kind, n in {"box": {"cubes": 1}, "sphere": {"spheres": 1}, "cylinder": {"cylinders": 1},
                        "capsule": {"cylinders": 1, "spheres": 2}}[p.kind].items():
            counts[kind] += n
    got = {name: {k: len(e[k]) for k in ("cubes", "spheres", "cylinders")} for name, e in entities.items()}
    assert got == expected
    for i in range(tiny_env.num_robots):  # every robot's base, legs, feet and arm are there
        mine = [name for name in got if name.startswith(f"robot{i}/")]
        assert {f"robot{i}/base", f"robot{i}/LF_SHANK", f"robot{i}/arm_fore"} <= set(mine)
        assert sum(got[n]["spheres"] for n in mine) >= 4  # four feet at least
    box = entities["payload"]["cubes"][0]["size"]
    assert sorted(round(v, 4) for v in box.values()) == sorted(round(v, 4) for v in tiny_env.sim.team.payload_extents)
