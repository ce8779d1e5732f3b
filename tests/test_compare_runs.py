"""paper_figs.compare_runs on two tiny synthetic metrics files (no simulation)."""

from __future__ import annotations

import csv
import gzip

import numpy as np
import pytest

from paper_figs.compare_runs import main, samples_axis, training_seconds

ITERATIONS = 30
LAST = 20  # the table's medians are over the last 20 iterations


def last_twenty(early: float, median: float, outlier: float) -> list[float]:
    """10 early values, then 20 whose median is ``median`` (11 at it, 9 outliers above), so a
    median over the wrong rows gives another number."""
    return [early] * (ITERATIONS - LAST) + [median] * 11 + [outlier] * 9


def write_metrics(path, columns: dict[str, list[float]]):
    rows = [{"step": i + 1, "perf/total_samples": 1000 * (i + 1)} | {k: v[i] for k, v in columns.items()}
            for i in range(ITERATIONS)]
    opener = gzip.open if str(path).endswith(".gz") else open
    with opener(path, "wt", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return str(path)


@pytest.fixture
def two_runs(tmp_path):
    plain = write_metrics(tmp_path / "plain.csv", {
        "walk/xy_vel_rmse": last_twenty(0.5, 0.123, 0.4), "walk/xy_vel_rmse_motionless": [0.6] * ITERATIONS,
        "walk/yaw_rate_rmse": last_twenty(0.3, 0.087, 0.2), "walk/yaw_rate_rmse_motionless": [0.25] * ITERATIONS,
        "episode/length_s@done": last_twenty(10.0, 27.5, 29.0), "train/value_loss": [1e-3] * ITERATIONS,
        "train/entropy": np.linspace(70, 72, ITERATIONS).tolist(), "train/clip_frac": [0.2] * ITERATIONS,
        "perf/rollout_time_s": last_twenty(3.0, 2.222, 2.5),
        "perf/update_time_s": last_twenty(2.0, 1.111, 1.5), "perf/samples_per_s": last_twenty(900, 4321, 5000),
        "curriculum/terrain_level": np.linspace(3, 4, ITERATIONS).tolist(),
        "hinge_error_m": last_twenty(0.003, 0.00182, 0.004)})
    # the gzipped one logs neither yaw-rate RMSE nor terrain levels: those curves are skipped
    gzipped = write_metrics(tmp_path / "fast.csv.gz", {
        "walk/xy_vel_rmse": last_twenty(0.5, 0.234, 0.4), "walk/xy_vel_rmse_motionless": [0.6] * ITERATIONS,
        "episode/length_s@done": last_twenty(10.0, 26.5, 29.0), "train/value_loss": [2e-3] * ITERATIONS,
        "train/entropy": [71.0] * ITERATIONS, "train/clip_frac": [0.1] * ITERATIONS,
        "perf/update_time_s": last_twenty(2.0, 0.777, 0.9), "perf/samples_per_s": last_twenty(900, 8765, 9000)})
    return plain, gzipped


def table_row(stdout: str, label: str) -> list[str]:
    return next(line.split() for line in stdout.splitlines() if line.split()[:1] == [label])


def test_figure_and_table(two_runs, tmp_path, capsys):
    plain, gzipped = two_runs
    out = tmp_path / "figs" / "curves.png"
    main([f"recipe={plain}", f"bf16={gzipped}", "--out", str(out), "--title", "test", "--window", "5"])
    assert out.stat().st_size > 10_000
    stdout = capsys.readouterr().out
    # arm, iterations, samples [M], xy, xy still, yaw, yaw still, length, rollout, update, samples/s, terrain,
    # hinge [mm]
    assert table_row(stdout, "recipe") == ["recipe", "30", "0.03", "0.123", "0.600", "0.087", "0.250", "27.5",
                                           "2.222", "1.111", "4321", "3.67", "1.82"]
    assert table_row(stdout, "bf16") == ["bf16", "30", "0.03", "0.234", "0.600", "-", "-", "26.5", "-", "0.777",
                                         "8765", "-", "-"]


def test_arms_are_tabulated_at_equal_sample_counts(two_runs, tmp_path, capsys):
    """``--at-samples``: the medians of the 20 iterations around the first to reach each count
    (rows 0-13 around 5 k samples, rows 14-29 around 25 k; not the last 20), "-" past the log."""
    plain, gzipped = two_runs
    main([f"recipe={plain}", f"bf16={gzipped}", "--out", str(tmp_path / "c.png"),
          "--at-samples", "0.005", "0.025", "1"])
    rows = [line.split() for line in capsys.readouterr().out.splitlines()
            if line.split()[:1] in (["0.005"], ["0.025"], ["1"])]
    # samples M, arm, xy RMSE, xy still, distance ratio (not logged), episode length
    assert rows == [["0.005", "recipe", "0.500", "0.600", "-", "10.0"], ["0.005", "bf16", "0.500", "0.600", "-", "10.0"],
                    ["0.025", "recipe", "0.400", "0.600", "-", "29.0"], ["0.025", "bf16", "0.400", "0.600", "-", "29.0"],
                    ["1", "recipe", "-", "-", "-", "-"], ["1", "bf16", "-", "-", "-", "-"]]


def test_arms_are_tabulated_at_equal_iterations_whatever_their_batch(tmp_path, capsys):
    """``--at-iterations``: the rows around the K-th iteration of each arm, so an arm with 4x the
    samples an iteration (W = 8192 against 2048) is read at the same updates, not the same samples."""
    xy = np.linspace(0.7, 0.1, ITERATIONS).tolist()  # iteration k (1-based) logs 0.7 - 0.6 (k - 1) / 29
    small = write_metrics(tmp_path / "small.csv", {"walk/xy_vel_rmse": xy})
    big = tmp_path / "big.csv"
    with open(small) as f:
        rows = list(csv.DictReader(f))
    for row in rows:  # the same curve per iteration, four times the samples
        row["perf/total_samples"] = str(4 * int(row["perf/total_samples"]))
    with open(big, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    main([f"w2048={small}", f"w8192={big}", "--out", str(tmp_path / "c.png"), "--at-iterations", "5", "25",
          "--at-samples", "0.02"])
    out = capsys.readouterr().out
    by_iteration = out[out.index("around each iteration"):]
    rows = [line.split()[:3] for line in by_iteration.splitlines() if line.split()[:1] in (["5"], ["25"])]
    # iteration 5 is row 4: median of rows 0-13 (iterations 1-14); iteration 25 is row 24: rows 14-29
    early, late = np.median(xy[0:14]), np.median(xy[14:30])
    assert rows == [["5", "w2048", f"{early:.3f}"], ["5", "w8192", f"{early:.3f}"],
                    ["25", "w2048", f"{late:.3f}"], ["25", "w8192", f"{late:.3f}"]]
    by_samples = out[out.index("around each sample count"):out.index("around each iteration")]
    at_20k = {line.split()[1]: line.split()[2] for line in by_samples.splitlines() if line.split()[:1] == ["0.02"]}
    assert at_20k["w2048"] != at_20k["w8192"]  # 20 k samples: iteration 20 of one, iteration 5 of the other


def test_resumed_logs_count_from_their_first_row():
    fresh = {"perf/total_samples": np.array([10.0, 20.0, 30.0]) * 1e6}
    resumed = {"perf/total_samples": np.array([500.0, 510.0, 520.0]) * 1e6}
    x, label = samples_axis({"fresh": fresh, "resumed": resumed})
    assert x["resumed"].tolist() == [0.0, 10.0, 20.0] and x["fresh"].tolist() == [0.0, 10.0, 20.0]
    assert "since" in label
    x, label = samples_axis({"fresh": fresh})
    assert x["fresh"].tolist() == [10.0, 20.0, 30.0] and label == "samples [M]"


@pytest.mark.parametrize("case", ["no_equals", "missing_file", "no_columns", "duplicate_label", "not_gzip"])
def test_bad_input_is_one_line_and_exit_2(case, two_runs, tmp_path, capsys):
    plain, _ = two_runs
    unrelated = tmp_path / "other.csv"
    unrelated.write_text("foo,bar\n1,2\n")
    fake_gz = tmp_path / "plain_text.csv.gz"
    fake_gz.write_text("step,perf/total_samples\n1,2\n")
    runs = {"no_equals": [plain], "missing_file": ["a=" + str(tmp_path / "nowhere.csv")],
            "no_columns": [f"a={plain}", f"b={unrelated}"], "duplicate_label": [f"a={plain}", f"a={plain}"],
            "not_gzip": [f"a={fake_gz}"]}[case]
    with pytest.raises(SystemExit) as e:
        main(runs + ["--out", str(tmp_path / "x.png")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error" in err
    assert not (tmp_path / "x.png").exists()


def test_figures_are_written_as_palette_pngs_smaller_than_rgba(tmp_path):
    """``results_file.save_figure`` (every figure script's writer) stores 256 colours, not RGBA."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    from paper_figs.results_file import save_figure

    def figure():
        fig, ax = plt.subplots(figsize=(6, 4))
        x = np.linspace(0, 10, 2000)
        for k in range(6):
            ax.plot(x, np.sin(x * (k + 1)) + 0.05 * np.random.default_rng(k).normal(size=x.size), alpha=0.5)
        return fig

    figure().savefig(tmp_path / "rgba.png", dpi=110)
    save_figure(figure(), str(tmp_path / "out" / "palette.png"))
    with Image.open(tmp_path / "out" / "palette.png") as image:
        assert image.mode == "P" and image.size == Image.open(tmp_path / "rgba.png").size
    assert (tmp_path / "out" / "palette.png").stat().st_size < 0.6 * (tmp_path / "rgba.png").stat().st_size


def test_training_seconds_charge_compilations_as_a_median_iteration():
    """A start's and a resume's compilation (iterations over 3x the median) count as the median."""
    t = np.array([25.0, 1.0, 1.0, 1.2, 20.0, 0.8, 1.0])
    assert training_seconds(t).tolist() == pytest.approx([1.0, 2.0, 3.0, 4.2, 5.2, 6.0, 7.0])


def test_arms_are_tabulated_at_equal_card_time(tmp_path, capsys):
    """``--at-seconds``: an arm whose iterations take 2 s is read at half the iterations of one
    whose take 1 s; a log without the time columns is refused in one line."""
    xy = np.linspace(0.7, 0.1, ITERATIONS).tolist()
    fast = write_metrics(tmp_path / "fast.csv", {"walk/xy_vel_rmse": xy, "perf/rollout_time_s": [0.6] * ITERATIONS,
                                                 "perf/update_time_s": [0.4] * ITERATIONS})
    slow = write_metrics(tmp_path / "slow.csv", {"walk/xy_vel_rmse": xy, "perf/rollout_time_s": [1.5] * ITERATIONS,
                                                 "perf/update_time_s": [0.5] * ITERATIONS})
    main([f"fast={fast}", f"slow={slow}", "--out", str(tmp_path / "c.png"), "--at-seconds", "24"])
    out = capsys.readouterr().out
    rows = {line.split()[1]: line.split()[2] for line in out[out.index("around each second"):].splitlines()
            if line.split()[:1] == ["24"]}
    # 24 s: row 23 of the fast arm (rows 13-29), row 11 of the slow one (rows 1-20)
    assert rows == {"fast": f"{np.median(xy[13:30]):.3f}", "slow": f"{np.median(xy[1:21]):.3f}"}
    untimed = write_metrics(tmp_path / "untimed.csv", {"walk/xy_vel_rmse": xy})
    with pytest.raises(SystemExit) as e:
        main([f"fast={fast}", f"untimed={untimed}", "--out", str(tmp_path / "d.png"), "--at-seconds", "5"])
    assert e.value.code == 2 and "untimed: no perf/rollout_time_s" in capsys.readouterr().err
