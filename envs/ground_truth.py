"""Ground-truth regions of attraction by brute-force simulation (DESIGN §2), cached on disk.

A sample state is in the true RoA of the goal iff its closed-loop trajectory reaches the goal
region and then stays in it for ``hold`` seconds in a row, within ``horizon`` seconds.
Trajectories that become non-finite fail, and by default (``exits_fail=True``, the engine's
reading) so do those that leave X along a non-periodic dimension. Samples
are the centres of the ``s**M`` sub-cells of every grid cell (``samples_per_cell = s**M``,
default ``2**M``), in cell-major order, so ``inside.reshape(n_cells, samples_per_cell)``
groups them by cell and ``true_fraction`` is the per-cell mean — the form
``rl_roa.roa.roa_ratio`` / ``false_positive`` expect.

Cache: ``<cache_dir>/<sha256>.npz`` with the key hashing every parameter (system and its
physical parameters, controller configuration and its outputs on fixed probe states, grid,
sampling, horizon, hold, control period, format version). ``cache_dir`` defaults to
``$RL_ROA_CACHE/ground_truth`` when ``RL_ROA_CACHE`` is set, else
``~/.cache/rl_roa/ground_truth``.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from rl_roa.envs.base import trig_backend, using_trig
from rl_roa.envs.closed_loop import as_system

import rl_roa.grid as grid_module
from rl_roa.system import in_box

__all__ = ["GroundTruth", "ground_truth_roa", "default_cache_dir"]

_FORMAT = 2  # 2: controller fingerprint probes the goal box too


def default_cache_dir() -> Path:
    """``$RL_ROA_CACHE/ground_truth`` if set, else ``~/.cache/rl_roa/ground_truth``."""
    root = os.environ.get("RL_ROA_CACHE")
    base = Path(root) if root else Path.home() / ".cache" / "rl_roa"
    return base / "ground_truth"


@dataclass
class GroundTruth:
    """Result of :func:`ground_truth_roa`.

    Attributes
    ----------
    grid : rl_roa.Grid
    samples_per_cell : int
    inside : ndarray of bool, shape (n_cells * samples_per_cell,)
        Per sample (cell-major, see :meth:`rl_roa.Grid.sub_cell_points`): in the true
        RoA of the goal.
    true_fraction : ndarray of float, shape (n_cells,)
        Share of each cell's samples in the true RoA.
    params : dict
        Everything the cache key was made of.
    seconds : float
        Simulation time (of the run that filled the cache).
    propagations : int
        Integrator steps x states simulated (of that run).
    from_cache : bool
    cells : ndarray of int64 or None
        The simulated cells when only a subset was asked for (then ``inside`` holds their
        samples only, in that order, and ``true_fraction`` is NaN on the other cells); None
        when every cell was simulated.
    """

    grid: Any
    samples_per_cell: int
    inside: np.ndarray
    true_fraction: np.ndarray
    params: dict = field(default_factory=dict)
    seconds: float = 0.0
    propagations: int = 0
    from_cache: bool = False
    cells: np.ndarray | None = None

    @property
    def volume_fraction(self) -> float:
        """Estimated vol(true RoA) / vol(X) (over the simulated cells)."""
        return float(np.nanmean(self.true_fraction))

    def samples(self) -> np.ndarray:
        """The sample states, shape (len(inside), M)."""
        return self.grid.sub_cell_points(self.samples_per_cell, self.cells)

    def scores(self, estimated) -> dict[str, float]:
        """``roa_ratio`` and ``false_positive`` of an estimated RoA mask (n_cells,).

        On a cell subset these are the subset estimates (ratio of sums over the subset,
        false positives per simulated cell), unbiased for a uniformly random subset.
        """
        from rl_roa.roa import false_positive, roa_ratio

        est = np.asarray(estimated, dtype=bool)
        sel = slice(None) if self.cells is None else self.cells
        tf = self.true_fraction[sel]
        return {
            "roa_ratio": roa_ratio(est[sel], tf),
            "false_positive": false_positive(est[sel], tf),
        }


def _fingerprint(controller, system) -> str:
    """Hash of the controller's outputs on fixed probe states (plus its config).

    The probes cover X and, densely, the goal box: controllers that differ only near the
    goal (a car told to stop there) must not share a cached truth.
    """
    rng = np.random.default_rng(12345)
    low, high = system.state_space.low, system.state_space.high
    probes = [rng.uniform(low, high, size=(2048, low.size))]
    goal = getattr(system, "goal", None)
    if goal is not None:
        c, w = np.asarray(goal.center, float), np.asarray(goal.halfwidth, float)
        probes.append(rng.uniform(np.maximum(c - w, low), np.minimum(c + w, high), (512, c.size)))
    probes = np.concatenate(probes)
    with np.errstate(all="ignore"):
        out = np.asarray(controller(probes), dtype=np.float64)
    h = hashlib.sha256(np.ascontiguousarray(out).tobytes())
    cfg = getattr(controller, "config", None)
    if callable(cfg):
        h.update(json.dumps(cfg(), sort_keys=True, default=str).encode())
    return h.hexdigest()


def _in_box(system, x: np.ndarray) -> np.ndarray:
    """Finite and inside X along the non-periodic dimensions, (N,)."""
    check = getattr(system, "in_state_space", None)
    if check is not None:
        return check(x)
    return in_box(x, system.state_space.low, system.state_space.high, system.periodic)


def _simulate(system, controller, x, n_periods, substeps, hold_periods, exits_fail=True):
    """Return per-sample success flags for one chunk of start states."""
    n = len(x)
    success = np.zeros(n, dtype=bool)
    idx = np.arange(n)
    streak = np.zeros(n, dtype=np.int64)
    cur = x.copy()
    steps = 0
    in_goal = system.goal.contains(cur)
    streak[in_goal] = 1
    for _ in range(n_periods):
        if len(idx) == 0:
            break
        with np.errstate(all="ignore"):
            u = controller(cur)
        cur = system.step_batch(cur, u, n_substeps=substeps)
        steps += len(idx) * substeps
        in_goal = system.goal.contains(cur)
        streak = np.where(in_goal, streak + 1, 0)
        done = streak > hold_periods
        alive = _in_box(system, cur) if exits_fail else np.all(np.isfinite(cur), axis=1)
        success[idx[done]] = True
        keep = alive & ~done
        if not np.all(keep):
            idx, cur, streak = idx[keep], cur[keep], streak[keep]
    return success, steps


def _simulate_cells(args, chunk):
    """One chunk of cells (a parallel task): success flags of their samples and steps.

    Runs with the caller's trigonometry backend, so that a worker's trajectories are the
    caller's to the bit.
    """
    sysobj, controller, grid, spc, n_periods, substeps, hold_periods, exits_fail, trig = args
    x = grid.sub_cell_points(spc, chunk)
    with using_trig(trig):
        return _simulate(sysobj, controller, x, n_periods, substeps, hold_periods, exits_fail)


def ground_truth_roa(
    system,
    controller,
    grid,
    samples_per_cell: int | None = None,
    horizon: float | None = None,
    hold: float | None = None,
    *,
    control_period: float | None = None,
    cache_dir: str | os.PathLike | None = None,
    use_cache: bool = True,
    chunk_size: int = 2**16,
    progress: bool = True,
    cells=None,
    exits_fail: bool | None = None,
    ray_address: str | None = None,
    num_cpus: int | None = None,
) -> GroundTruth:
    """Ground-truth RoA of the goal region by simulating the closed loop from sub-cell samples.

    Parameters
    ----------
    system : str or env or StateAdapter
        E.g. ``"rl_roa/Pendulum-v0"`` (see :func:`rl_roa.envs.closed_loop.as_system`).
    controller : callable or str
        Batched controller or a registered name (:func:`rl_roa.envs.get_controller`).
    grid : rl_roa.Grid
        Grid of X whose cells get a ``true_fraction``.
    samples_per_cell : int, optional
        ``s**M`` sub-cell samples per cell; default ``2**M``.
    horizon, hold : float, optional
        Simulated seconds and the time a trajectory must stay in the goal (defaults: the
        system's ``DEFAULT_HORIZON`` / ``DEFAULT_HOLD``, else 20 s / 1 s).
    control_period : float, optional
        Zero-order-hold period of the controller (default the system's ``dt``).
    cache_dir : path, optional
        See the module docstring. ``use_cache=False`` neither reads nor writes it.
    chunk_size : int
        States simulated together.
    progress : bool
        Show a tqdm progress bar over chunks.
    cells : array_like of int, optional
        Simulate only these cells (e.g. a random subset of a large 4-D grid); see
        :attr:`GroundTruth.cells` and :meth:`GroundTruth.scores`.
    exits_fail : bool, optional
        A trajectory that leaves X (along a non-periodic dimension) fails — the reading that
        matches the engine, which sends such images to its sink. False follows trajectories
        outside X (only non-finite states fail): the physical basin. Default: the system's
        ``stop_outside``, else True.
    ray_address : str, optional
        Simulate the chunks as Ray tasks (:func:`rl_roa.parallel.parallel_map`): ``"local"``
        (a local instance of ``num_cpus`` workers, or this process when Ray is not
        installed), ``"auto"`` or a cluster address. None (default): this process. The
        chunks are the same either way, so the result is identical. Ray is an optional
        extra (``rl-roa[ray]``).
    num_cpus : int, optional
        Workers of a local Ray instance started here.

    Returns
    -------
    GroundTruth
    """
    sysobj = as_system(system)
    if exits_fail is None:
        exits_fail = bool(getattr(sysobj, "stop_outside", True))
    if isinstance(controller, str):
        from rl_roa.envs.controllers import get_controller

        controller = get_controller(sysobj, controller)
    m = grid.ndim
    if m != sysobj.state_space.shape[0]:
        raise ValueError(f"grid has {m} dimensions, the system {sysobj.state_space.shape[0]}")
    spc = 2**m if samples_per_cell is None else int(samples_per_cell)
    horizon = float(getattr(sysobj, "DEFAULT_HORIZON", 20.0) if horizon is None else horizon)
    hold = float(getattr(sysobj, "DEFAULT_HOLD", 1.0) if hold is None else hold)
    period = float(sysobj.dt if control_period is None else control_period)
    substeps = int(round(period / sysobj.sim_dt))
    if substeps < 1 or abs(period / sysobj.sim_dt - substeps) > 1e-9:
        raise ValueError(f"control_period={period} is not a multiple of sim_dt={sysobj.sim_dt}")
    if horizon <= 0 or hold < 0 or hold > horizon:
        raise ValueError(f"need 0 <= hold <= horizon and horizon > 0, got {hold}, {horizon}")
    if cells is not None:
        cells = np.unique(np.asarray(cells, dtype=np.int64).reshape(-1))
        if cells.size == 0 or cells[0] < 0 or cells[-1] >= grid.n_cells:
            raise ValueError(f"cells must be flat indices in [0, {grid.n_cells}), got {cells}")
    n_periods = int(np.ceil(horizon / period - 1e-9))
    hold_periods = int(np.ceil(hold / period - 1e-9))

    params = {
        "format": _FORMAT,
        "system": type(sysobj).__name__,
        "env_id": getattr(sysobj, "ENV_ID", ""),
        "system_params": sysobj.params() if hasattr(sysobj, "params") else {},
        "controller": _fingerprint(controller, sysobj),
        "grid": grid.to_dict(),
        "samples_per_cell": spc,
        "horizon": horizon,
        "hold": hold,
        "control_period": period,
        "sim_dt": sysobj.sim_dt,
        "goal": [sysobj.goal.center.tolist(), sysobj.goal.halfwidth.tolist()],
        "cells": None if cells is None else hashlib.sha256(cells.tobytes()).hexdigest(),
        "exits_fail": bool(exits_fail),
        "trig": trig_backend(),  # torch and numpy differ by an ulp (envs.base.fast_sin)
    }
    key = hashlib.sha256(json.dumps(params, sort_keys=True, default=str).encode()).hexdigest()
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = cache / f"{key}.npz"
    n_todo = grid.n_cells if cells is None else len(cells)
    # The per-cell and per-sample arrays below, checked before the first is allocated.
    need, limit = (
        16 * grid.n_cells + 8 * n_todo + 2 * n_todo * spc,
        grid_module.DEFAULT_MEMORY_LIMIT,
    )
    if need > limit:
        raise grid_module.GridTooLargeError(
            f"ground truth on {n_todo:,} cells x {spc} samples needs about "
            f"{need / 2**30:.2f} GiB, over the limit of {limit / 2**30:.2f} GiB "
            "(RL_ROA_MEMORY_LIMIT)"
        )
    todo = np.arange(grid.n_cells) if cells is None else cells
    n_samples = len(todo) * spc

    def fractions(inside):
        frac = np.full(grid.n_cells, np.nan)
        frac[todo] = inside.reshape(len(todo), spc).mean(axis=1)
        return frac

    if use_cache and path.exists():
        with np.load(path, allow_pickle=False) as z:
            inside = np.unpackbits(z["inside"], count=n_samples).astype(bool)
            return GroundTruth(
                grid,
                spc,
                inside,
                fractions(inside),
                params,
                float(z["seconds"]),
                int(z["propagations"]),
                from_cache=True,
                cells=cells,
            )

    t0 = time.perf_counter()
    inside = np.zeros(n_samples, dtype=bool)
    cells_per_chunk = max(1, chunk_size // spc)
    starts = range(0, len(todo), cells_per_chunk)
    if progress:
        from rl_roa.progress import progress as track

        starts = track(starts, desc="ground truth", unit="chunk", disable=False)
    total_steps = 0
    if ray_address is None:
        for c0 in starts:
            chunk = todo[c0 : c0 + cells_per_chunk]
            x = grid.sub_cell_points(spc, chunk)
            ok, steps = _simulate(
                sysobj, controller, x, n_periods, substeps, hold_periods, exits_fail
            )
            inside[c0 * spc : c0 * spc + len(x)] = ok
            total_steps += steps
    else:
        from rl_roa.parallel import parallel_map

        task = partial(
            _simulate_cells,
            (
                sysobj,
                controller,
                grid,
                spc,
                n_periods,
                substeps,
                hold_periods,
                exits_fail,
                params["trig"],
            ),
        )
        chunks = [todo[c0 : c0 + cells_per_chunk] for c0 in range(0, len(todo), cells_per_chunk)]
        done = parallel_map(task, chunks, ray_address=ray_address, num_cpus=num_cpus)
        c0 = 0
        for chunk, (ok, steps) in zip(chunks, done, strict=True):
            inside[c0 * spc : (c0 + len(chunk)) * spc] = ok
            total_steps += steps
            c0 += len(chunk)
    seconds = time.perf_counter() - t0
    if use_cache:
        cache.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
        np.savez_compressed(
            tmp,
            inside=np.packbits(inside),
            seconds=seconds,
            propagations=total_steps,
            params=json.dumps(params, sort_keys=True, default=str),
        )
        os.replace(tmp, path)
    return GroundTruth(
        grid, spc, inside, fractions(inside), params, seconds, total_steps, cells=cells
    )
