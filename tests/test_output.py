"""pgjax.output: strict JSON, unambiguous CSV columns, curves that bridge missing points."""

import csv
import json
import math

import numpy as np
import pytest

from pgjax import output


def test_json_writes_nan_as_null_at_any_depth(tmp_path):
    path = output.write_json(
        tmp_path / "a.json",
        {"x": [1.0, math.nan], "y": {"z": np.array([np.nan, 2.0]), "w": np.float32(np.nan)}},
    )
    assert json.loads(path.read_text()) == {"x": [1.0, None], "y": {"z": [None, 2.0], "w": None}}


def test_csv_is_long_format_and_refuses_a_column_name_twice(tmp_path):
    metrics = {"loss": np.array([[1.0, np.nan], [3.0, 4.0]])}
    path = output.write_metrics_csv(
        tmp_path / "m.csv", [7, 8], {"steps_total": np.array([16, 32])}, metrics
    )
    rows = list(csv.DictReader(path.open()))
    assert [(r["seed"], r["update"], r["steps_total"], r["loss"]) for r in rows] == [
        ("7", "1", "16", "1"),
        ("7", "2", "32", ""),
        ("8", "1", "16", "3"),
        ("8", "2", "32", "4"),
    ]
    with pytest.raises(ValueError, match="steps_total"):
        output.write_metrics_csv(
            tmp_path / "n.csv",
            [7, 8],
            {"steps_total": np.arange(2)},
            {"steps_total": metrics["loss"]},
        )


def _lines_and_bands(figure):
    axes = figure.axes[0]
    return axes.get_lines(), axes.collections, [t.get_text() for t in axes.get_legend().get_texts()]


def test_curves_bridge_updates_without_a_value_and_one_seed_has_no_band():
    x = np.arange(1, 7)
    returns = np.array([[1.0, np.nan, 3.0, np.nan, np.nan, 6.0]])
    lines, bands, legend = _lines_and_bands(
        output.curves_figure({"PPO, seed 0": (x, returns)}, title="t", xlabel="x", ylabel="y")
    )
    (line,) = lines
    np.testing.assert_array_equal(line.get_xdata(), [1, 3, 6])  # one line through the gaps
    np.testing.assert_array_equal(line.get_ydata(), [1.0, 3.0, 6.0])
    assert len(bands) == 0 and legend == ["PPO, seed 0"]


def test_several_seeds_get_their_mean_and_a_min_max_band():
    x = np.arange(1, 4)
    returns = np.array([[1.0, np.nan, 3.0], [3.0, np.nan, 5.0]])
    lines, bands, legend = _lines_and_bands(
        output.curves_figure({"A2C": (x, returns)}, title="t", xlabel="x", ylabel="y", markers=True)
    )
    np.testing.assert_array_equal(lines[0].get_ydata(), [2.0, 4.0])
    assert lines[0].get_marker() == "o"
    assert len(bands) == 1 and legend == ["A2C: mean over 2 seeds", "A2C: min–max over seeds"]


# ----------------------------------------------- a folder held against other processes

HOLDER = """
import sys, time
from pgjax import output
output.hold_folder(sys.argv[1])
print("held", flush=True)
time.sleep(120)
"""


def _holder(folder):
    """A process that holds `folder`, once it says so."""
    import subprocess
    import sys

    process = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(folder)], stdout=subprocess.PIPE, text=True
    )
    assert process.stdout.readline() == "held\n"
    return process


def test_a_folder_held_by_a_live_process_is_refused_naming_it_and_freed_by_its_kill(tmp_path):
    import signal

    holder = _holder(tmp_path)
    try:
        with pytest.raises(output.FolderInUse) as refused:
            output.FolderLock(tmp_path).acquire()
        assert str(refused.value) == (
            f"{tmp_path}: in use by another pgjax process (pid {holder.pid}); wait for it to "
            "end, or use another folder"
        )
    finally:
        holder.send_signal(signal.SIGKILL)  # no clean-up runs: the kernel drops the lock
        assert holder.wait(timeout=60) == -signal.SIGKILL
    assert (tmp_path / output.LOCK_FILE).exists()  # left behind, and blocking nothing
    with output.FolderLock(tmp_path):
        assert (tmp_path / output.LOCK_FILE).read_text() == f"{__import__('os').getpid()}\n"
        # held here now: a second hold, even of this process, is refused until released
        with pytest.raises(output.FolderInUse):
            output.FolderLock(tmp_path).acquire()
    output.FolderLock(tmp_path).acquire().release()


def test_a_process_holds_a_folder_once_until_it_releases_its_holds(tmp_path):
    output.hold_folder(tmp_path)
    output.hold_folder(tmp_path / ".")  # the same folder again: already held, no conflict
    with pytest.raises(output.FolderInUse):
        output.FolderLock(tmp_path).acquire()
    output.release_folders()
    output.FolderLock(tmp_path).acquire().release()
