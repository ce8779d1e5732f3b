"""eval.cli: one set of flags for every command that runs a policy; quiet, one-line errors."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import pytest
import warp as wp

import eval.diagnose.falls as falls
import eval.export.record as record
import eval.export.video as video
import eval.suite as suite
import eval.walking as walking
import scenarios.play as play
from eval.cli import FLAGS, Defaults, add_policy_flags, parse

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: every command that runs a policy, and the shared flags it has no use for
COMMANDS = {"play": (play.main, ()), "eval.walking": (walking.main, ()), "eval.export.video": (video.main, ("worlds",)),
            "eval.export.record": (record.main, ("worlds",)), "eval.suite": (suite.main, ("command",)),
            "eval.diagnose.falls": (falls.main, ())}


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_command_has_the_shared_flags_with_their_defaults(name, capsys):
    main, omitted = COMMANDS[name]
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    shown = " ".join(capsys.readouterr().out.split())  # argparse wraps the help lines
    for flag in FLAGS:
        assert (f"--{flag}" in shown) != (flag in omitted), flag
    assert "--envs" not in shown and "--json" not in shown and "--csv" not in shown  # hidden aliases
    if "seconds" not in omitted and name != "eval.export.video" and name != "eval.export.record":
        assert "on the CPU" in shown  # the defaults of a GPU and of the CPU


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_robots_is_taken_by_every_command(name, tmp_path):
    main, _ = COMMANDS[name]
    with pytest.raises(SystemExit, match=r"no policy folder") as e:
        main(["--policy", str(tmp_path / "none"), "--robots", "3", "--device", "cpu", "--seconds", "1"])
    assert "\n" not in str(e.value)


@pytest.mark.skipif(wp.get_cuda_device_count() > 0, reason="this machine has a GPU")
def test_a_cuda_device_without_a_gpu_is_one_line_suggesting_the_cpu(tmp_path):
    with pytest.raises(SystemExit, match=r"^eval.walking: --device cuda:0: .*use --device cpu$"):
        walking.main(["--policy", str(tmp_path / "none"), "--device", "cuda:0"])


def test_defaults_are_sized_for_the_device_and_old_names_still_work():
    p = argparse.ArgumentParser()
    add_policy_flags(p, Defaults(worlds=(256, 16), seconds=(30.0, 10.0), out="x.json"))
    args = parse(p, "t", ["--policy", "p", "--device", "cpu"])
    assert (args.worlds, args.seconds, args.out) == (16, 10.0, "x.json")
    args = parse(p, "t", ["--policy", "p", "--device", "cpu", "--envs", "3", "--json", "y.json", "--seconds", "2"])
    assert (args.worlds, args.seconds, args.out) == (3, 2.0, "y.json")
    with pytest.raises(SystemExit, match=r"^t: --worlds must be positive"):
        parse(p, "t", ["--policy", "p", "--device", "cpu", "--worlds", "0"])
    with pytest.raises(SystemExit, match=r"^t: --robots must be positive"):
        parse(p, "t", ["--policy", "p", "--device", "cpu", "--robots", "-2"])


def test_a_command_is_quiet_on_a_cpu_machine(tmp_path):
    done = subprocess.run([sys.executable, "-m", "eval.walking", "--policy", str(tmp_path / "none"), "--device", "cpu"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode != 0
    lines = done.stderr.strip().splitlines()  # no Warp banner, no CUDA driver warning: the error alone
    assert len(lines) == 1 and lines[0].startswith("eval.walking: no policy folder"), done.stderr
    assert done.stdout == ""


@pytest.mark.slow
def test_walking_prints_one_line_and_writes_the_json(tiny_policy_dir, tmp_path, capsys):
    path = str(tmp_path / "walk.json")
    out = walking.main(["--policy", tiny_policy_dir, "--worlds", "1", "--seconds", "0.2", "--device", "cpu",
                        "--command", "0.3", "0", "0", "--out", path])
    printed = capsys.readouterr()
    assert printed.out.strip().splitlines() == [walking.summary_line(out)]
    assert "m/s" in printed.out and printed.err.strip().splitlines()[-1] == f"wrote {path}"
    with open(path) as f:
        assert json.load(f)["xy_vel_rmse"] == pytest.approx(out["xy_vel_rmse"])
