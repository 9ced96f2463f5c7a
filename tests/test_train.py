"""The ``train`` executable: progress output, and argparse errors (usage line, exit 2) for every
out-of-range argument instead of a traceback."""

import subprocess
import sys
from pathlib import Path

import pytest

from mcsps_ros import train


def test_train_cli_prints_progress_and_final_metric(capsys):
    assert train.main(["--iterations", "3", "--retest", "20", "--every", "1"]) == 0
    out = capsys.readouterr().out
    assert "iteration     3" in out
    assert "final best: balancing_steps" in out


@pytest.mark.parametrize("option, value, low", [
    ("--iterations", "-1", 0),
    ("--trajectories", "0", 1),
    ("--retest", "0", 1),
    ("--swarm-size", "0", 1),
    ("--every", "0", 1),
    ("--seed", "-1", 0),
    ("--every", "1.5", 1),
])
def test_out_of_range_argument_is_an_argparse_error(capsys, option, value, low):
    with pytest.raises(SystemExit) as exc:
        train.main([option, value])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: train")
    assert f"train: error: argument {option}: must be an integer >= {low}, got" in err and value in err


def test_lowest_accepted_values_run(capsys):
    assert train.main(["--iterations", "0", "--trajectories", "1", "--retest", "1", "--swarm-size", "1",
                       "--every", "1", "--seed", "0"]) == 0
    assert "1 particles, 0 iterations, M = 1" in capsys.readouterr().out


@pytest.mark.parametrize("argv", [["--every", "0"], ["--iterations", "-1"]])
def test_executable_gives_no_traceback(argv):
    script = Path(sys.executable).parent / "train"
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "mcsps_ros.train"]
    result = subprocess.run(cmd + argv + ["--retest", "5"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.splitlines()[-1].startswith(f"train: error: argument {argv[0]}:")
