"""L-NN: a Lyapunov neural network (Richards, Berkenkamp & Krause, CoRL 2018) in torch.

``V(z) = |phi(z)|^2`` on normalised differences ``z = (x - x*) / s`` where ``phi`` is the
positive-definite network of the paper: bias-free layers ``h -> tanh(W h)`` whose weight
``W = [G^T G + eps I; H]`` has full column rank (widths non-decreasing), so ``phi`` is
injective with ``phi(0) = 0`` and ``V`` is positive definite by construction.

Training follows the paper's growing level set, on the cell centres of the grid and the
true time-τ map (images computed once, so training spends no further propagations), after
an optional pretraining of ``V`` towards the L-LQR quadratic (``init="lqr"``, the default):

1. the current level ``c`` is the largest verified one on the training states (``V``
   decreases along the map at every training state of ``{V <= c}``, and the set fits in X);
2. the states of the enlarged set ``{V <= growth * c}`` are labelled *safe* when their
   trajectory (``rollout`` τ-steps, simulated once up front) enters ``{V <= c}``;
3. a few Adam steps minimise ``relu(V(x) / c' - 1)`` on safe states (pull them into the
   target level ``c' = growth * c``), ``relu(1 - V(x) / c')`` on unsafe states below it (push
   them out) and ``relu(V(phi_tau(x)) / V(x) - (1 - margin))`` (the decrease condition, relative, so
   that violations at small ``V`` — the ones that limit the level — weigh as much as others).

The estimate is the largest sublevel set of the best network (largest verified training
set) verified on the dense sample of X, like L-LQR and L-SoS.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from rl_roa.baselines._common import (
    as_closed_loop,
    box_level,
    cells_inside,
    check_grid,
    difference_box,
    on_states,
    verify_level,
)
from rl_roa.baselines.estimate import RoAEstimate
from rl_roa.grid import Grid

__all__ = ["lnn", "lyapunov_network"]


def lyapunov_network(ndim: int, hidden: Sequence[int] = (32, 32), eps: float = 1e-3, seed: int = 0):
    """The positive-definite network ``V(z) = |phi(z)|^2`` (a ``torch.nn.Module``, float64).

    Parameters
    ----------
    ndim : int
        Input dimension M.
    hidden : sequence of int
        Layer widths, non-decreasing and at least ``ndim``.
    eps : float
        ``G^T G + eps I`` keeps every layer injective.
    seed : int
        Initialisation seed.
    """
    import torch

    widths = [int(ndim), *(int(h) for h in hidden)]
    if len(widths) < 2 or any(b < a for a, b in zip(widths, widths[1:], strict=False)):
        raise ValueError(
            f"hidden widths must be non-decreasing and >= ndim={ndim}, got {tuple(hidden)}"
        )
    if not eps > 0:
        raise ValueError(f"eps must be positive, got {eps}")

    class LyapunovNetwork(torch.nn.Module):
        """``V(z) = |phi(z)|^2`` with injective tanh layers (Richards et al. 2018)."""

        def __init__(self) -> None:
            super().__init__()
            gen = torch.Generator().manual_seed(int(seed))
            self.g = torch.nn.ParameterList()
            self.h = torch.nn.ParameterList()
            for a, b in zip(widths, widths[1:], strict=False):
                std = 1.0 / np.sqrt(a)
                self.g.append(
                    torch.nn.Parameter(torch.randn(a, a, generator=gen, dtype=torch.float64) * std)
                )
                self.h.append(
                    torch.nn.Parameter(
                        torch.randn(b - a, a, generator=gen, dtype=torch.float64) * std
                    )
                )
            self.eps = float(eps)

        def forward(self, z):
            out = z
            for g, h in zip(self.g, self.h, strict=True):
                eye = torch.eye(g.shape[1], dtype=g.dtype)
                w = torch.cat([g.T @ g + self.eps * eye, h], dim=0)
                out = torch.tanh(out @ w.T)
            return torch.sum(out**2, dim=1)

    return LyapunovNetwork()


def _train_level(v, v1, ok1, c_box):
    """Largest verified level on the training states (images precomputed); numpy arrays."""
    cand = np.flatnonzero(v <= c_box)
    order = cand[np.argsort(v[cand], kind="stable")]
    tiny = 1e-12 * max(c_box, 1e-300)
    good = (ok1[order] & (v1[order] < v[order])) | (v[order] <= tiny)
    if np.all(good):
        return float(c_box)
    first = int(np.argmin(good))
    return float(v[order[first - 1]]) if first > 0 else 0.0


def _pretrain_quadratic(net, cl, grid, z, scale, steps: int, lr: float) -> dict:
    """Fit ``V`` to the L-LQR quadratic near the goal (its 20 % lowest training states)."""
    import torch

    from rl_roa.baselines.llqr import closed_loop_jacobian, lyapunov_matrix

    a, kind = closed_loop_jacobian(cl, grid)
    p = lyapunov_matrix(a, np.eye(grid.ndim), kind)
    pz = torch.as_tensor(p * np.outer(scale, scale))
    with torch.no_grad():
        vq = torch.einsum("ni,ij,nj->n", z, pz, z)
        near = vq <= torch.quantile(vq, 0.2)
        zn, target = z[near], vq[near] / vq[near].max()
        keep = target > 1e-9
        zn, target = zn[keep], target[keep]
    opt = torch.optim.Adam(net.parameters(), lr=5 * lr)
    loss = torch.zeros(())
    for _ in range(int(steps)):
        opt.zero_grad()
        loss = torch.mean((torch.log(net(zn)) - torch.log(target)) ** 2)
        loss.backward()
        opt.step()
    return {"kind": kind, "P": p.tolist(), "log_mse": float(loss.detach())}


def lnn(
    system_or_map,
    grid: Grid,
    *,
    goal=None,
    hidden: Sequence[int] = (32, 32),
    n_iterations: int = 12,
    steps_per_iteration: int = 60,
    lr: float = 1e-3,
    growth: float = 2.0,
    rollout: int = 5,
    decrease_margin: float = 0.05,
    decrease_weight: float = 10.0,
    initial_fraction: float = 0.01,
    samples_per_cell: int | None = None,
    margin: float = 0.0,
    init: str = "lqr",
    pretrain_steps: int = 300,
    seed: int = 0,
    num_threads: int | None = 1,
) -> RoAEstimate:
    """L-NN estimate of the RoA of the goal (see the module docstring).

    Parameters
    ----------
    system_or_map : ClosedLoopMap or callable
        The true closed loop (a plain time-τ map needs ``goal=``).
    grid : Grid
        Training states are its cell centres; the estimate is a mask on its cells.
    goal : array_like, shape (M,), optional
    hidden : sequence of int
        Network widths (default (32, 32)).
    n_iterations : int
        Growth iterations of the level set.
    steps_per_iteration : int
        Adam steps per iteration (full batch).
    lr : float
        Adam learning rate.
    growth : float
        Target level ``growth * c`` of each iteration (> 1).
    rollout : int
        τ-steps simulated from every training state to label it safe.
    decrease_margin : float
        Relative decrease asked for in training (the verification asks for ``margin``).
    decrease_weight : float
        Weight of the decrease loss.
    initial_fraction : float
        Target set (share of the training states with the smallest V) while no level is
        verified yet.
    samples_per_cell : int, optional
        Final decrease-check samples per cell (default ``2**M``).
    margin : float
        Required relative decrease in the final verification.
    init : {"lqr", "random"}
        ``"lqr"``: first fit V to the L-LQR quadratic (Lyapunov equation of the
        linearisation, ``pretrain_steps`` Adam steps on the log of V near the goal), so that
        training starts from a verified level where a random network has none (e.g. the
        acrobot, whose nearest cell centres mostly leave the true RoA). ``"random"``: the
        network's random initialisation.
    pretrain_steps : int
    seed : int
    num_threads : int, optional
        torch threads while training (restored afterwards); None leaves them alone.

    Returns
    -------
    RoAEstimate
        ``description`` holds the architecture and the per-iteration training log (verified
        level and training coverage).
    """
    import torch

    t0 = time.perf_counter()
    grid = check_grid(grid)
    if not growth > 1:
        raise ValueError(f"growth must be > 1, got {growth}")
    if int(rollout) < 1:
        raise ValueError(f"rollout must be >= 1, got {rollout}")
    if init not in ("lqr", "random"):
        raise ValueError(f"init must be 'lqr' or 'random', got {init!r}")
    if not 0 < initial_fraction < 1:
        raise ValueError(f"initial_fraction must lie in (0, 1), got {initial_fraction}")
    cl = as_closed_loop(system_or_map, grid, goal=goal)
    p0, e0 = cl.propagations, cl.evaluations
    m = grid.ndim
    lo, hi = difference_box(grid, cl.goal)
    scale = (hi - lo) / 2
    old_threads = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(int(num_threads))
    try:
        net = lyapunov_network(m, hidden, seed=seed)

        def V(e: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                z = torch.as_tensor(np.asarray(e, dtype=np.float64) / scale)
                return net(z).numpy()

        # Training data: cell centres, their images and rollout end points (one simulation).
        x = grid.cell_centers()
        y1 = cl.map(x)
        ok1 = grid.contains(y1)
        end = y1.copy()
        alive = ok1.copy()
        for _ in range(int(rollout) - 1):
            idx = np.flatnonzero(alive)
            if len(idx) == 0:
                break
            end[idx] = cl.map(end[idx])
            alive[idx] = grid.contains(end[idx])
        z = torch.as_tensor(grid.wrap_difference(x - cl.goal) / scale)
        z1 = torch.as_tensor(
            np.where(ok1[:, None], grid.wrap_difference(y1 - cl.goal), 0.0) / scale
        )
        zk = torch.as_tensor(
            np.where(alive[:, None], grid.wrap_difference(end - cl.goal), 0.0) / scale
        )
        pretrain = {}
        if init == "lqr":
            pretrain = _pretrain_quadratic(net, cl, grid, z, scale, pretrain_steps, lr)
        log: list[dict] = []
        best_state, best_cov = None, -1.0
        for it in range(int(n_iterations) + 1):
            with torch.no_grad():
                v, v1, vk = net(z).numpy(), net(z1).numpy(), net(zk).numpy()
            c_box = box_level(V, grid, cl.goal, per_cell=1, max_points=2**16)
            c = _train_level(v, v1, ok1, c_box)
            cov = float(np.mean(v <= c)) if c > 0 else 0.0
            log.append({"iteration": it, "level": c, "train_coverage": cov})
            if cov > best_cov:
                best_cov = cov
                best_state = {k: t.detach().clone() for k, t in net.state_dict().items()}
            if it == int(n_iterations):
                break
            target = growth * c if c > 0 else float(np.quantile(v, initial_fraction))
            target = min(target, c_box)
            # Safe: the trajectory enters the verified set; before any level is verified,
            # it ends closer to the goal (in V) than every training state.
            reached = alive & (vk <= (c if c > 0 else float(np.min(v))))
            safe = (v <= c) | reached
            in_set = v <= target
            safe_t = torch.as_tensor(np.flatnonzero(safe))
            unsafe_t = torch.as_tensor(np.flatnonzero(in_set & ~safe))
            dec_t = torch.as_tensor(np.flatnonzero(in_set & ok1))
            esc_t = torch.as_tensor(np.flatnonzero(in_set & ~ok1))
            # A fresh optimiser each iteration: Adam's momentum from the previous target set
            # would otherwise keep moving V after the loss has reached zero.
            opt = torch.optim.Adam(net.parameters(), lr=lr)
            for _ in range(int(steps_per_iteration)):
                opt.zero_grad()
                loss = torch.zeros((), dtype=torch.float64)
                if len(safe_t):
                    loss = loss + torch.relu(net(z[safe_t]) / target - 1.0).mean()
                push = torch.cat([unsafe_t, esc_t]) if len(esc_t) else unsafe_t
                if len(push):
                    loss = loss + torch.relu(1.0 - net(z[push]) / target).mean()
                if len(dec_t):
                    vx = net(z[dec_t])
                    vy = net(z1[dec_t])
                    # Relative to V(x): violations at small V limit the level the most.
                    dec = torch.relu(vy / vx - (1.0 - decrease_margin))
                    loss = loss + decrease_weight * dec.mean()
                loss.backward()
                opt.step()
            log[-1]["loss"] = float(loss.detach())
        net.load_state_dict(best_state)

        spc = 2**m if samples_per_cell is None else int(samples_per_cell)
        points = grid.sub_cell_points(spc)
        c_box = box_level(V, grid, cl.goal)
        level, vinfo = verify_level(V, cl, grid, points, c_box, margin=margin)
        inside, samples_in = cells_inside(V, grid, cl.goal, level, points, spc)
    finally:
        if num_threads is not None:
            torch.set_num_threads(old_threads)
    goal_vec = cl.goal.copy()
    V_states = on_states(V, grid, goal_vec)

    return RoAEstimate(
        grid=grid,
        inside=inside,
        level=level,
        samples_inside=samples_in,
        samples_per_cell=spc,
        method="lnn",
        V=V_states,
        description={
            "hidden": [int(h) for h in hidden],
            "scale": scale.tolist(),
            "goal": goal_vec.tolist(),
            "n_iterations": int(n_iterations),
            "steps_per_iteration": int(steps_per_iteration),
            "rollout": int(rollout),
            "growth": float(growth),
            "init": init,
            "pretrain": pretrain,
            "training_log": log,
            "level_box": c_box,
            "limited_by": vinfo["limited_by"],
            "violation": vinfo["violation"],
            "samples_per_cell": spc,
        },
        propagations=cl.propagations - p0,
        seconds=time.perf_counter() - t0,
        evaluations=cl.evaluations - e0,
        checked=vinfo["checked"],
    )
