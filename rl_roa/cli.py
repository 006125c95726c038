"""The ``rl-roa`` command line: ``rl-roa analyze`` and ``rl-roa benchmark``.

This module sits on top of the engine and may import the benchmark envs (and, for a saved
policy, Stable-Baselines3); the engine itself never does.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from rl_roa.usage import (
    USER_ERRORS,
    UsageError,
    check_analyze_args,
    check_env,
    check_grid_memory,
    one_line,
)

__all__ = ["main", "parse_grid", "load_controller", "load_transitions"]


def parse_grid(text: str, ndim: int) -> dict:
    """``"2^14"`` → ``{"subdiv": 14}``; ``"64x64"`` → ``{"shape": (64, 64)}``; ``"64"`` → all."""
    text = text.strip().lower()
    try:
        if text.startswith("2^"):
            return {"subdiv": int(text[2:])}
        if "x" in text:
            shape = tuple(int(t) for t in text.split("x"))
            if len(shape) != ndim:
                raise ValueError
            return {"shape": shape}
        return {"shape": (int(text),) * ndim}
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--grid {text!r}: use 2^K (K bisections), N (N per dimension) or AxB… with {ndim} "
            "factors"
        ) from None


def load_controller(spec: str, env_id: str):
    """A batched controller from a built-in name, ``module:callable`` or a saved SB3 policy.

    ``module:callable`` may name a controller (``(N, M) -> (N, U)``) or a factory taking no
    arguments that returns one. A path ending in ``.zip`` is loaded with SB3's
    ``load`` for SAC/TD3/PPO/… and queried deterministically on the env's observations.
    """
    if spec.endswith(".zip"):
        from rl_roa.callbacks import policy_controller

        return policy_controller(spec, env_id)
    if ":" in spec:
        module, _, name = spec.partition(":")
        try:
            obj = getattr(importlib.import_module(module), name)
        except ImportError as e:
            raise UsageError(f"--controller {spec}: cannot import {module!r} ({e})") from None
        except AttributeError:
            raise UsageError(f"--controller {spec}: module {module!r} has no {name!r}") from None
        if isinstance(obj, type) or (callable(obj) and _takes_no_arguments(obj)):
            obj = obj()
        if not callable(obj):
            raise TypeError(f"{spec} is not callable")
        return obj
    from rl_roa.envs.controllers import controller_names, get_controller

    try:
        return get_controller(env_id, spec)
    except ValueError:
        names = ", ".join(n for _, n in controller_names(env_id)) or "none"
        raise UsageError(
            f"--controller {spec!r}: not a built-in controller of {env_id} (built-ins: {names}), "
            "a module:callable or a saved SB3 policy (.zip)"
        ) from None


def _takes_no_arguments(fn) -> bool:
    import inspect

    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):
        return False
    return all(
        p.default is not p.empty or p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD) for p in params
    )


def _analyze(args: argparse.Namespace) -> int:
    from rl_roa import analyze
    from rl_roa.analysis import PRUNE_AUTO_CELLS
    from rl_roa.envs.closed_loop import closed_loop_map, default_grid
    from rl_roa.refine import gpmg

    check_analyze_args(args)
    system = check_env(args.env)
    ndim = len(system.periodic)
    grid = default_grid(system, **parse_grid(args.grid, ndim))
    # Before the ground truth or any sample: both allocate per cell.
    check_grid_memory(grid, pruned=grid.n_cells > PRUNE_AUTO_CELLS and args.escape != "ignore")
    controller = load_controller(args.controller, args.env)
    phi = closed_loop_map(system, controller, tau=args.tau, stop_outside=not args.follow_outside)
    goal = getattr(getattr(system, "goal", None), "center", None)
    halfwidth = getattr(getattr(system, "goal", None), "halfwidth", None)
    if args.targets == "image" and goal is None:
        raise UsageError(f"--targets image anchors the GP at the goal, and {args.env} has none")
    if args.source == "model" and (args.follow_outside or args.targets != "displacement"):
        raise UsageError("--follow-outside and --targets apply to --source probe only")
    if args.targets != "displacement" and args.method != "gpmg":
        raise UsageError(f"--targets shapes the GP of --method gpmg, not of {args.method}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    truth = None
    t0 = time.perf_counter()
    if args.ground_truth:
        from rl_roa.envs.ground_truth import ground_truth_roa

        truth = ground_truth_roa(
            args.env,
            controller,
            grid,
            horizon=args.truth_horizon,
            exits_fail=not args.follow_outside,
            progress=True,
        )
    t_truth = time.perf_counter() - t0

    if args.source == "model":
        return _analyze_model(args, system, grid, controller, truth, t_truth, out)
    if args.method in ("llqr", "lsos", "lnn"):
        return _baseline(args, phi, grid, truth, out)

    t0 = time.perf_counter()
    history: list[dict] = []
    sigma = None
    extra: dict = {}
    if args.method == "topmg":
        result = analyze(
            phi, grid, padding=args.padding, rule=args.rule, escape=args.escape, show_progress=True
        )
        from rl_roa.refine import goal_attractor

        node = goal_attractor(result, goal, halfwidth)
        propagations = phi.propagations  # the analysis; the audit's are reported apart
        if args.audit and node is not None:  # the true map's certificate, tested
            from rl_roa.refine import search_counterexamples, strict_fallback

            rng = np.random.default_rng(args.seed)
            before = phi.propagations
            found = search_counterexamples(phi, result, node, args.audit, rng=rng)
            if found.failed and args.rule == "downset":
                held = result.recurrent_share(node)
                result, found, _ = strict_fallback(
                    phi, result, node, found, args.audit, confidence=args.confidence, rng=rng
                )
                if result.rule == "strict":
                    # What the down-set RoA held, and why the audit failed it.
                    extra.update(rule_fallback="strict", recurrent_in_roa_downset=held)
            extra["audit_propagations"] = int(phi.propagations - before)
            extra.update(found.summary(args.confidence))
    else:
        run = gpmg(
            phi,
            grid,
            samples=args.samples,
            rounds=args.rounds,
            per_round=args.per_round,
            strategy=args.strategy,
            confidence=args.confidence,
            goal_point=goal,
            goal_halfwidth=halfwidth,
            budget=args.budget,
            true_fraction=None if truth is None else truth.true_fraction,
            seed=args.seed,
            rule=args.rule,
            escape=args.escape,
            calibrate=args.calibrate,
            checks=args.checks,
            audit=args.audit,
            fit_kwargs={"anchor": goal} if args.targets == "image" else None,
            show_progress=True,
        )
        result, node, history, sigma = run.analysis, run.goal, run.history, run.sigma
        propagations = run.propagations
        if history and history[-1].get("rule_fallback"):  # as --method topmg reports it
            last = history[-1]
            extra.update(
                rule_fallback=last["rule_fallback"],
                recurrent_in_roa_downset=last["recurrent_in_roa_downset"],
            )
        if run.audit is not None:
            extra.update(run.audit.summary(args.confidence))
    seconds = time.perf_counter() - t0

    head = {"env": args.env, "controller": args.controller, "method": args.method, "tau": phi.tau}
    if args.follow_outside:
        head["follow_outside"] = True
    if args.method == "gpmg" and args.targets != "displacement":
        head["targets"] = args.targets
    return _report(
        result,
        node,
        truth,
        out,
        head,
        {"propagations": int(propagations), **extra},
        seconds,
        t_truth,
        sigma=sigma,
        history=history,
        names=getattr(system, "state_names", None),
        goal=(goal, halfwidth),
    )


def load_transitions(path) -> dict:
    """Recorded transitions from an ``.npz``: ``states``, ``actions``, ``next_states``.

    Optional: ``dones`` (or ``terminated`` / ``truncated``, combined) and ``dt`` (a scalar or
    one value per row, which must all agree), as written by
    ``np.savez(path, **TransitionRecorder.get_transitions())``.
    """
    with np.load(path, allow_pickle=False) as z:
        missing = [k for k in ("states", "actions", "next_states") if k not in z]
        if missing:
            raise ValueError(f"{path} lacks {missing}; it holds {sorted(z.files)}")
        data = {k: np.asarray(z[k]) for k in ("states", "actions", "next_states")}
        if "dones" in z:
            data["dones"] = np.asarray(z["dones"], dtype=bool)
        elif "terminated" in z or "truncated" in z:
            n = len(data["states"])
            data["dones"] = np.zeros(n, dtype=bool)
            for k in ("terminated", "truncated"):
                if k in z:
                    data["dones"] |= np.asarray(z[k], dtype=bool).reshape(-1)
        if "dt" in z:
            dt = np.unique(np.asarray(z["dt"], dtype=np.float64).reshape(-1))
            if dt.size != 1:
                raise ValueError(f"{path}: the transitions have several dt values {dt[:5]}")
            data["dt"] = float(dt[0])
    return data


def _analyze_model(args, system, grid, controller, truth, t_truth, out: Path) -> int:
    """``--source model``: the RoA through a GP of the recorded open-loop dynamics."""
    from rl_roa import analyze
    from rl_roa.dynamics_model import DynamicsModel, system_outside
    from rl_roa.refine import goal_attractor

    if args.data is None:
        raise UsageError("--source model needs --data transitions.npz")
    data = load_transitions(args.data)
    dt = data.get("dt", float(system.dt))
    tau = args.tau if args.tau is not None else float(getattr(system, "DEFAULT_TAU", 1.0))
    t0 = time.perf_counter()
    low = getattr(system, "action_space", None)
    bounds = None if low is None else (low.low, low.high)
    model = DynamicsModel.fit(
        data["states"],
        data["actions"],
        data["next_states"],
        grid,
        dt,
        dones=data.get("dones"),
        max_pairs=args.max_pairs,
        action_bounds=bounds,
        seed=args.seed,
    )
    mmap = model.closed_loop_map(
        controller,
        tau,
        confidence=args.confidence,
        corners=args.corners,
        outside=args.outside or system_outside(system, grid),
        seed=args.seed,
    )
    result = analyze(mmap, grid, rule=args.rule, escape=args.escape, show_progress=True)
    seconds = time.perf_counter() - t0
    goal = getattr(getattr(system, "goal", None), "center", None)
    halfwidth = getattr(getattr(system, "goal", None), "halfwidth", None)
    node = goal_attractor(result, goal, halfwidth)
    head = {
        "env": args.env,
        "controller": args.controller,
        "method": "gpmg",
        "source": "model",
        "tau": tau,
    }
    middle = {
        "propagations": 0,
        "recorded_transitions": int(model.info["n_input"]),
        "model_pairs": int(model.info["n_fit"]),
        "model_rmse": model.info["holdout_rmse"],
        "extrapolating_share": mmap.diagnostics["extrapolating_share"],
        "samples": mmap.n_samples,
    }
    info = {"model": model.info, "map": mmap.diagnostics}
    outputs = {
        "extra": {"model": info},
        "names": getattr(system, "state_names", None),
        "goal": (goal, halfwidth),
    }
    return _report(result, node, truth, out, head, middle, seconds, t_truth, **outputs)


def _report(
    result,
    node,
    truth,
    out: Path,
    head: dict,
    middle: dict,
    seconds: float,
    t_truth: float,
    *,
    sigma=None,
    history=(),
    extra: dict | None = None,
    names=None,
    goal=(None, None),
) -> int:
    """Summary table, report (figures, ``index.html``), ``analysis.json``, ``result.json``.

    ``goal`` is the goal point and box half-widths the goal attractor ``node`` was chosen by
    (:func:`rl_roa.refine.goal_reason` explains the choice in the summary).
    """
    from rl_roa.refine import goal_reason
    from rl_roa.report import write_report

    grid = result.grid
    summary = {
        **head,
        "grid": list(grid.shape),
        "cells": grid.n_cells,
        "morse_nodes": result.n_morse,
        "attractors": len(result.attractors),
        "goal_node": node,
        "goal_reason": goal_reason(result, goal[0], goal[1], names=names),
        "coverage": None if node is None else result.coverage(node),
        "recurrent_in_roa": None if node is None else result.recurrent_share(node),
        **middle,
        "seconds": round(seconds, 3),
        "seconds_ground_truth": round(t_truth, 3),
        "stages": {k: round(v, 4) for k, v in result.seconds.items()},
    }
    if truth is not None:
        summary.update(_truth_setting(truth))
    if truth is not None and node is not None:
        summary.update(result.compare(node, truth.true_fraction))
    strict = result.under_strict()
    if node is not None and strict is not None and strict is not result:  # DESIGN §1.6: both
        summary["coverage_strict"] = strict.coverage(node)
        if truth is not None:
            scores = strict.compare(node, truth.true_fraction)
            summary.update({f"{k}_strict": v for k, v in scores.items()})
    history = list(history)
    write_report(
        out,
        result,
        history=history,
        sigma=sigma,
        extra=summary,
        title=f"rl-roa analyze: {head.get('env')} / {head.get('controller')}",
        names=names,
        goal_node=node,
        goal_reason=summary["goal_reason"],
        history_name="coverage.png",
        labels=False,  # analysis.json holds them
    )
    result.to_json(out / "analysis.json")
    payload = {"summary": summary, "history": history, **(extra or {})}
    (out / "result.json").write_text(json.dumps(payload, default=str, indent=1))
    _print_summary(summary, out)
    return 0


#: ``recurrent_in_roa`` above this share of X gets a note under the summary table.
RECURRENT_NOTE = 0.01


def _print_summary(summary: dict, out: Path) -> None:
    reason = summary.get("goal_reason")
    if reason:  # the sentence that says what the coverage below means
        print(f"goal: {reason}")
    width = max(len(k) for k in summary)
    for k, v in summary.items():
        if k == "goal_reason":
            continue
        if isinstance(v, float):
            v = f"{v:.4f}"
        print(f"{k:<{width}}  {v}")
    held = summary.get("recurrent_in_roa") or 0.0
    if held > RECURRENT_NOTE:
        print(
            f"note: {held:.1%} of X in this RoA lies in recurrent, non-attracting Morse sets "
            "(rule downset assumes they have measure zero); --rule strict certifies without them"
        )
    print(f"wrote {out}/result.json, figures and the report {out}/index.html")


def _truth_setting(truth) -> dict:
    """What the scores are measured against: the truth's horizon and its rule at X's edge."""
    return {
        "truth_horizon": truth.params["horizon"],
        "truth_exits_fail": truth.params["exits_fail"],
    }


def _baseline(args: argparse.Namespace, phi, grid, truth, out: Path) -> int:
    """``--method llqr|lsos|lnn``: a Lyapunov baseline, scored like GPMG and TopMG."""
    from rl_roa.baselines import estimate_roa

    estimate = estimate_roa(args.method, phi, grid)
    summary = {
        "env": args.env,
        "controller": args.controller,
        "method": args.method,
        "grid": list(grid.shape),
        "cells": grid.n_cells,
        "level": estimate.level,
        "coverage": float(estimate.inside.mean()),
        "propagations": int(estimate.propagations),
        "seconds": round(estimate.seconds, 3),
    }
    if truth is not None:
        summary.update(_truth_setting(truth), **estimate.compare(truth.true_fraction))
    estimate.plot(out / "roa.png", true_fraction=None if truth is None else truth.true_fraction)
    estimate.to_json(out / "analysis.json")
    (out / "result.json").write_text(json.dumps({"summary": summary}, default=str, indent=1))
    _print_summary(summary, out)
    return 0


def _benchmark(args: argparse.Namespace) -> int:
    if args.suite == "paper":
        from rl_roa.benchmark import run_paper_suite

        rows = args.rows.split(",") if args.rows else None
        methods = args.methods.split(",") if args.methods else None
        seeds = tuple(range(args.seeds))
        run_paper_suite(
            rows,
            methods,
            quick=args.quick,
            seeds=seeds,
            out_dir=args.out,
            ray_address=args.ray_address,
        )
        print((Path(args.out) / "paper_tables.md").read_text())
        print(f"wrote {args.out}/paper_tables.md and results.json")
        return 0
    root = Path(__file__).resolve().parents[1] / "benchmarks"
    script = root / "bench_perf.py"
    if not script.is_file():
        print(f"the perf suite needs the repository's benchmarks/ ({script})", file=sys.stderr)
        return 2
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_perf", script)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench.main((["--quick"] if args.quick else []) + ["--out", str(args.out)])


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``rl-roa``."""
    parser = argparse.ArgumentParser(prog="rl-roa", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    a = sub.add_parser("analyze", help="Morse graph and RoA of a controller on a benchmark env")
    a.add_argument("--env", default="rl_roa/Pendulum-v0")
    a.add_argument(
        "--controller",
        default="lqr",
        help="built-in name, module:callable, or a saved SB3 policy (.zip)",
    )
    a.add_argument("--method", choices=("gpmg", "topmg", "llqr", "lsos", "lnn"), default="gpmg")
    a.add_argument("--confidence", type=float, default=0.95)
    a.add_argument("--samples", type=int, default=300)
    a.add_argument("--rounds", type=int, default=0)
    a.add_argument("--per-round", type=int, default=10)
    a.add_argument("--strategy", choices=("roa", "sigma", "uniform"), default="roa")
    a.add_argument("--budget", type=int, default=None, help="propagation budget")
    a.add_argument(
        "--checks", type=int, default=0, help="GPMG: test trajectories per round (counterexamples)"
    )
    a.add_argument(
        "--audit",
        type=int,
        default=40,
        help="GPMG/TopMG: trajectories that test the final certificate (0: none)",
    )
    a.add_argument(
        "--calibrate",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="GPMG: widen σ by the GP's leave-one-out errors",
    )
    a.add_argument("--grid", default="2^14")
    a.add_argument("--tau", type=float, default=None, help="seconds (default: the env's)")
    a.add_argument("--padding", type=float, default=1.0, help="TopMG padding in cells")
    a.add_argument("--rule", choices=("downset", "strict"), default="downset")
    a.add_argument("--escape", choices=("conservative", "ignore"), default="conservative")
    a.add_argument("--ground-truth", action=argparse.BooleanOptionalAction, default=True)
    a.add_argument(
        "--truth-horizon", type=float, default=None, help="simulated seconds (default: env's)"
    )
    a.add_argument(
        "--follow-outside",
        action="store_true",
        help="follow trajectories outside X (the map and the truth) instead of failing them "
        "at its edge: the paper's reading of the acrobot",
    )
    a.add_argument(
        "--targets",
        choices=("displacement", "image"),
        default="displacement",
        help="GPMG: the GP models y - x, or the images relative to the goal (long tau)",
    )
    a.add_argument("--seed", type=int, default=0)
    a.add_argument(
        "--source",
        choices=("probe", "model"),
        default="probe",
        help="probe: roll out the true closed loop (GPMG); model: a GP of the recorded "
        "open-loop dynamics (--data), zero propagations",
    )
    a.add_argument("--data", default=None, help="transitions .npz for --source model")
    a.add_argument("--max-pairs", type=int, default=200, help="model source: GP size")
    a.add_argument("--corners", choices=("mean", "samples"), default="mean")
    a.add_argument(
        "--outside",
        choices=("escape", "clip"),
        default=None,
        help="model states beyond X: escape (sink) or clip (systems saturating at X); "
        "default: the system's (clip for stock Pendulum-v1 and MountainCarContinuous-v0)",
    )
    a.add_argument("--out", default="out/analyze")
    a.add_argument("--debug", action="store_true", help="show the traceback of an error")
    a.set_defaults(func=_analyze)

    b = sub.add_parser("benchmark", help="benchmark suites")
    b.add_argument("--suite", choices=("paper", "perf"), default="paper")
    b.add_argument("--quick", action="store_true", help="small grids and budgets")
    b.add_argument("--rows", default=None, help="comma-separated row keys, e.g. pend-lqr")
    b.add_argument("--methods", default=None, help="comma-separated: gpmg,topmg,llqr,lsos,lnn")
    b.add_argument("--seeds", type=int, default=1, help="seeds per stochastic method")
    b.add_argument("--out", default="out/benchmark")
    b.add_argument(
        "--ray-address",
        default=None,
        help="run ground truths and rows x seeds on Ray (pip install 'rl-roa[ray]'): "
        "'local', 'auto' or a cluster address; default: this process",
    )
    b.add_argument("--debug", action="store_true", help="show the traceback of an error")
    b.set_defaults(func=_benchmark)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``rl-roa`` console script.

    A user's mistake (:data:`rl_roa.usage.USER_ERRORS`) prints one line to stderr, what was
    wrong and what would be accepted, and returns 2 (argparse's status for usage errors);
    ``--debug`` raises it with its traceback instead. Anything else is a bug and raises.
    """
    args = build_parser().parse_args(argv)
    np.set_printoptions(precision=4, suppress=True)
    try:
        return int(args.func(args) or 0)
    except USER_ERRORS as e:
        if getattr(args, "debug", False):
            raise
        print(f"rl-roa {args.command}: error: {one_line(e)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
