"""The ``skyshield`` command line as a user runs it."""

import csv
import subprocess
import sys

import pytest

from skyshield.cli import main


def test_fly_writes_table_csv_and_figure(tmp_path, capsys):
    out = tmp_path / "fly"
    assert main(["fly", "--scenario", "test", "--episodes", "3", "--seed", "7",
                 "--out", str(out), "--figures", "2"]) == 0
    printed = capsys.readouterr().out
    assert "min sep" in printed and "conflict-free" in printed
    rows = list(csv.DictReader((out / "episodes.csv").open()))
    assert [int(r["seed"]) for r in rows] == [7, 8, 9]
    assert {"total_reward", "conflicts", "min_separation", "reached_goal", "steps"} <= set(rows[0])
    for k in range(2):
        png = out / f"trajectory_ep{k:03d}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not (out / "trajectory_ep002.png").exists()


def test_fly_accepts_a_scenario_file(tmp_path):
    path = tmp_path / "one.toml"
    path.write_text("[[obstacles]]\nradius = 1.0\npath = 7\n")
    assert main(["fly", "--scenario", str(path), "--out", str(tmp_path / "o"),
                 "--figures", "0"]) == 0
    assert (tmp_path / "o" / "episodes.csv").exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["fly", "--episodes", "0"], "--episodes: expected a positive integer"),
        (["fly", "--episodes", "many"], "--episodes: expected a positive integer"),
        (["fly", "--seed", "-1"], "--seed: expected a non-negative integer"),
        (["fly", "--scenario", "mars"], "unknown scenario 'mars'"),
        (["fly", "--scenario", "missing.toml"], "does not exist"),
        (["fly", "--planner-params", "1", "2", "9"], "planner parameters must be in"),
        (["fly", "--planner-params", "1", "nan", "1"], "expected a finite number"),
        (["fly", "--figures", "-1"], "--figures: must be ≥ 0"),
        (["fly", "--warp"], "unrecognized arguments: --warp"),
        (["jump"], "invalid choice: 'jump'"),
        ([], "the following arguments are required"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("skyshield: error: ") and message in err
    assert len(err.splitlines()) == 1


def test_out_path_that_is_a_file_is_rejected(tmp_path, capsys):
    target = tmp_path / "file"
    target.write_text("x")
    assert main(["fly", "--out", str(target)]) == 2
    assert "not a directory" in capsys.readouterr().err


def test_console_script_has_no_traceback_on_bad_input():
    done = subprocess.run([sys.executable, "-m", "skyshield.cli", "fly", "--scenario", "mars"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert "Traceback" not in done.stderr and "unknown scenario" in done.stderr
