"""``eval.diagnose.falls``: how and when a policy's teams end their episodes."""

from __future__ import annotations

import json

import pytest

import eval.diagnose.falls as falls

SECONDS = 1.5
# an 8 m/s push at 0.1 s knocks the untrained team over within about a second (3 m/s did not)
KNOCKDOWN = ["--set", "randomization.push_speed_range=8,8", "--set", "randomization.push_time=0.1"]


def test_a_pushed_team_falls_and_the_end_is_recorded(tiny_policy_dir, tmp_path, capsys):
    path = tmp_path / "falls.json"
    out = falls.main(["--policy", tiny_policy_dir, "--worlds", "2", "--seconds", str(SECONDS), "--device", "cpu",
                      *KNOCKDOWN, "--json", str(path)])
    assert "eval:" in capsys.readouterr().err  # the rollout's progress bar (minutes at 64 worlds on a CPU)
    assert json.loads(path.read_text())["ends"] == out["ends"]
    for section in ("walking", "ends", "time_to_end_s", "base_contact_ends", "payload_tilt_deg", "base_height_m",
                    "swing_clearance_m", "device", "versions", "command"):
        assert section in out
    ends = out["ends"]
    assert ends["terminated_worlds"] == 2, "the push must end both episodes"
    assert ends["share_terminated"] == pytest.approx(1.0 - out["walking"]["survival"])
    for name, cause in ends["by_cause"].items():
        assert 0.0 <= cause["share_of_worlds"] <= 1.0 and 0.0 <= cause["share_of_ends"] <= 1.0
        # the same shares as eval.walking's: both count a world's first end
        assert cause["share_of_worlds"] == pytest.approx(out["walking"]["ended_by"][name])
    t = out["time_to_end_s"]
    assert sum(c["worlds"] for c in ends["by_cause"].values()) >= 2
    assert t["count"] == 2 and 0.1 < t["p10"] <= t["max"] <= SECONDS  # not before the push
    base = out["base_contact_ends"]
    # the pushed team's base contact is recorded with the robot that went down
    assert base["worlds"] == ends["by_cause"]["base_contact"]["worlds"] >= 1
    assert sum(base["robots_down_at_end_step"].values()) == base["worlds"]
    assert 0.0 <= base["share_first_down_with_leg_contact_before"] <= 1.0
    assert 0.0 <= base["leg_contact_share_of_steps"]["robot_down_last_second"] <= 1.0
    tilt = out["payload_tilt_deg"]
    assert tilt["at_end"]["count"] == 2 and 0.0 <= tilt["at_end"]["max"] <= tilt["max_last_second"]["max"] <= 180.0
    # every swing of the counted steps, the same ones eval.walking's swing height averages
    swings = out["swing_clearance_m"]
    assert swings["surviving_worlds"]["count"] == 0 and swings["ending_worlds"]["count"] > 0  # both worlds fell
    assert swings["ending_worlds"]["mean"] == pytest.approx(out["walking"]["swing_height_m"], rel=1e-6)
    height = out["base_height_m"]
    assert height["ending_worlds_run_median"]["count"] == 2 and -0.5 < height["ending_worlds_run_median"]["p50"] < 1.0


@pytest.mark.parametrize("args, message", [
    (["--set", "model.sim.nope=1"], "nope"),
    (["--seconds", "0"], "positive"),
])
def test_bad_input_is_one_line(tiny_policy_dir, args, message):
    with pytest.raises(SystemExit, match=message) as e:
        falls.main(["--policy", tiny_policy_dir, "--worlds", "1", "--seconds", "0.1", "--device", "cpu", *args])
    assert "\n" not in str(e.value)


def test_a_missing_policy_is_one_line(tmp_path):
    with pytest.raises(SystemExit, match="no policy folder") as e:
        falls.main(["--policy", str(tmp_path / "none")])
    assert "\n" not in str(e.value)
