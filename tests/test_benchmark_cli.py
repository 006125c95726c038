"""`rl-roa benchmark --suite paper --quick`: the tables in one command, ours beside the paper."""

from __future__ import annotations

import json
import subprocess
import sys

from rl_roa.apps.benchmark import ROWS


def test_quick_paper_suite_writes_tables_beside_the_paper(tmp_path):
    out = tmp_path / "paper"
    cmd = [
        sys.executable, "-m", "rl_roa.apps.cli", "benchmark", "--suite", "paper", "--quick",
        "--rows", "pend-lqr,car-learned", "--methods", "topmg,gpmg,llqr", "--seeds", "2",
        "--out", str(out),
    ]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    data = json.loads((out / "results.json").read_text())
    assert data["meta"]["quick"] is True and data["meta"]["seeds"] == [0, 1]
    runs = [r for r in data["results"] if "roa_ratio" in r]
    got = {(r["row"], r["method"]) for r in runs}
    # llqr is not a method of the learned car row: only the row's own methods run.
    assert got == {("pend-lqr", m) for m in ("topmg", "gpmg", "llqr")} | {
        ("car-learned", m) for m in ("topmg", "gpmg")
    }
    gpmg_seeds = sorted(r["seed"] for r in runs if r["method"] == "gpmg" and r["row"] == "pend-lqr")
    assert gpmg_seeds == [0, 1]  # stochastic methods run once per seed
    for r in runs:
        assert 0.0 <= r["false_positive"] <= 1.0 and r["propagations"] > 0
        assert r["roa_ratio"] != r["roa_ratio"] or 0.0 <= r["roa_ratio"] <= 1.0  # NaN allowed
    # The closed-loop TopMG certificate of the LQR pendulum is sound and large.
    (top,) = [r for r in runs if r["row"] == "pend-lqr" and r["method"] == "topmg"]
    assert top["roa_ratio"] > 0.8 and top["false_positive"] < 0.01
    table = (out / "paper_tables.md").read_text()
    pend = next(r for r in ROWS if r.key == "pend-lqr")
    paper_gpmg = pend.paper["gpmg"][0]
    assert f"({paper_gpmg:.2f})" in table  # the paper's figure beside ours
    assert "Pend (LQR)" in table and "Car (Learned)" in table
