"""User mistakes on the command line: one line on stderr, exit status 2, no traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rl_roa.apps.cli import main
from rl_roa.grid import Grid, GridTooLargeError


def _fails_in_one_line(argv, capsys, *expect: str) -> str:
    code = main(["analyze", *argv])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("rl-roa analyze: error: ")
    for text in expect:
        assert text in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize(
    ("argv", "expect"),
    [
        (["--controller", "nope"], ["'nope'", "built-ins: lqr", "module:callable", ".zip"]),
        (["--env", "rl_roa/Nope-v0"], ["rl_roa/Nope-v0", "rl_roa/Pendulum-v0", "Pendulum-v1"]),
        (["--env", "Nope-v9"], ["Nope-v9", "Use one of: rl_roa/Pendulum-v0"]),
        (["--confidence", "1.5"], ["--confidence 1.5", "between 0 and 1"]),
        (["--confidence", "0"], ["--confidence 0.0"]),
        (["--env", "CartPole-v1"], ["CartPole-v1", "discrete actions", "Use one of"]),
        (["--controller", "nomod:make"], ["cannot import 'nomod'"]),
        (["--controller", "numpy:no_such_controller"], ["has no 'no_such_controller'"]),
        (["--controller", "missing/policy.zip"], ["missing/policy.zip", "no such file"]),
        (["--source", "model", "--data", "missing.npz"], ["--data missing.npz", "no such file"]),
        (["--source", "model"], ["needs --data"]),
        (["--grid", "2^3x"], ["--grid '2^3x'", "2^K"]),
        (["--samples", "0"], ["--samples 0", "> 0"]),
    ],
)
def test_user_errors_print_one_line_and_exit_2(argv, expect, capsys, tmp_path):
    _fails_in_one_line([*argv, "--out", str(tmp_path / "out")], capsys, *expect)


def test_a_huge_grid_is_refused_before_anything_is_allocated(capsys, tmp_path):
    # The ground truth (on by default) would allocate 8 TiB of cell indices first.
    line = _fails_in_one_line(
        ["--grid", "2^40", "--method", "topmg", "--out", str(tmp_path)],
        capsys,
        "1,099,511,627,776 cells",
        "GiB",
        "the largest --grid that fits is 2^",
    )
    k = int(line.rsplit("2^", 1)[1])
    assert 16 <= k < 40


def test_the_ground_truth_checks_its_memory_before_allocating():
    from rl_roa.envs.ground_truth import ground_truth_roa

    grid = Grid.from_subdiv([-np.pi, -2 * np.pi], [np.pi, 2 * np.pi], 40, [True, False])
    with pytest.raises(GridTooLargeError, match="ground truth on 1,099,511,627,776 cells"):
        ground_truth_roa("rl_roa/Pendulum-v0", "lqr", grid, use_cache=False)


def test_an_existing_file_as_out_dir(capsys, tmp_path):
    f = tmp_path / "file"
    f.write_text("")
    _fails_in_one_line(["--out", str(f)], capsys, "is not a directory")


def test_console_script_exit_status_and_debug(tmp_path):
    exe = Path(sys.executable).with_name("rl-roa")
    cmd = [str(exe) if exe.exists() else sys.executable, "analyze", "--confidence", "1.5"]
    if not exe.exists():
        cmd[1:1] = ["-m", "rl_roa.apps.cli"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "Traceback" not in proc.stderr
    assert proc.stdout == ""
    debug = subprocess.run([*cmd, "--debug"], capture_output=True, text=True, timeout=300)
    assert debug.returncode == 1
    assert "Traceback" in debug.stderr and "UsageError" in debug.stderr
