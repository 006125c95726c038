"""``rl-roa analyze`` with no flags runs the env's recommended settings, audited, and says so."""

from __future__ import annotations

import argparse
import json

import pytest
import torch

from rl_roa.apps.cli import SETTING_FLAGS, build_parser, main
from rl_roa.settings import recommended_settings

torch.set_num_threads(1)


def _report(path):
    return json.loads((path / "report.json").read_text())


def test_default_flags_certify_the_lqr_pendulum_at_a_small_scale(tmp_path, capsys):
    """The env's settings (checks, audit, no calibration) with a smaller grid and budget."""
    from rl_roa.envs.controllers import make_env

    out = tmp_path / "pend"
    argv = ["analyze", "--env", "rl_roa/Pendulum-v0", "--controller", "lqr"]
    assert (
        main([*argv, "--grid", "2^10", "--samples", "100", "--rounds", "3", "--out", str(out)]) == 0
    )
    printed = capsys.readouterr().out
    payload = _report(out)
    summary, settings = payload["metrics"], payload["provenance"]["settings"]
    assert summary["goal_node"] is not None and summary["coverage"] > 0.1
    assert 0.3 < summary["roa_ratio"] <= 1.0 and summary["false_positive"] < 0.02
    # Audited by default: trajectories from the certified RoA on the true system.
    assert summary["audit_checked"] == 40 and summary["counterexamples"] == 0
    assert summary["precision_bound"] > 0.9 and 0 < summary["audit_propagations"]
    assert summary["audit_propagations"] < summary["propagations"]
    # The settings used are recorded: the env's, with the three flags given on top.
    env = recommended_settings(make_env("rl_roa/Pendulum-v0"), "lqr")
    expected = env.replace(subdiv=10, samples=100, rounds=3).to_dict()
    assert settings == expected
    assert (settings["checks"], settings["calibrate"], settings["per_round"]) == (4, False, 6)
    settings_from = payload["provenance"]["settings_from"]
    assert settings_from["overridden"] == ["grid", "rounds", "samples"]
    assert "RECOMMENDED['lqr']" in settings_from["recommended"]
    assert "overridden: grid, rounds, samples" in printed
    assert len(payload["history"]) == 3 + 1 + 1  # rounds 0-3, then the audit's entry


def test_no_goal_attractor_scores_zero_and_says_why(tmp_path, capsys):
    # On 8 x 8 cells the upright attractor's outer approximation spreads over X.
    out = tmp_path / "coarse"
    assert main(["analyze", "--method", "topmg", "--grid", "2^6", "--out", str(out)]) == 0
    capsys.readouterr()
    summary = _report(out)["metrics"]
    assert summary["goal_node"] is None
    assert summary["roa_ratio"] == 0.0 and summary["false_positive"] == 0.0
    assert summary["coverage"] == 0.0
    assert "goal box" in summary["no_goal_attractor"]
    assert summary["audit_skipped"].startswith("no goal attractor")


@pytest.mark.parametrize("method", ["topmg", "llqr"])
def test_every_method_carries_its_audit_and_audit_0_turns_it_off(method, tmp_path, capsys):
    argv = ["analyze", "--method", method, "--grid", "2^10", "--no-ground-truth"]
    assert main([*argv, "--out", str(tmp_path / "on")]) == 0
    on = _report(tmp_path / "on")["metrics"]
    assert on["audit_checked"] == 40 and on["counterexamples"] == 0
    assert on["precision_bound"] > 0.9 and on["audit_propagations"] > 0
    assert main([*argv, "--audit", "0", "--out", str(tmp_path / "off")]) == 0
    capsys.readouterr()
    off = _report(tmp_path / "off")["metrics"]
    assert "audit_checked" not in off and off["audit_skipped"] == "--audit 0"
    assert off["coverage"] == on["coverage"]  # the test changes nothing it passes


def test_help_shows_every_default_with_the_example_envs_value():
    parser = build_parser()
    analyze = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[
        "analyze"
    ]
    text = " ".join(analyze.format_help().split())
    from rl_roa.envs.controllers import make_env

    env = recommended_settings(make_env("rl_roa/Pendulum-v0"), "lqr")
    for flag in SETTING_FLAGS:
        value = getattr(env, flag)
        shown = {None: "all" if flag == "truth_cells" else "none"}.get(value, value)
        assert f"(e.g. {shown} for rl_roa/Pendulum-v0 with lqr)" in text, flag
    assert "(e.g. 2^14 for rl_roa/Pendulum-v0 with lqr)" in text  # --grid
    for action in analyze._actions:
        if action.dest != "help":
            assert "default" in (action.help or ""), action.dest
    # The flags default to None so that the env's settings show through.
    args = analyze.parse_args([])
    assert all(getattr(args, flag) is None for flag in SETTING_FLAGS) and args.grid is None
