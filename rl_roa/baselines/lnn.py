r"""L-NN: the Lyapunov neural network of Richards, Berkenkamp & Krause (CoRL 2018), in torch.

``V(z) = |phi(z)|^2`` on normalised differences ``z = (x - x*) / s`` where ``phi`` is the
positive-definite network of the paper: bias-free layers ``h -> tanh(W h)`` whose weight
``W = [G^T G + eps I; H]`` has full column rank (widths non-decreasing), so ``phi`` is
injective with ``phi(0) = 0`` and ``V`` is positive definite by construction.

**Certification** (the paper's Theorem 1 on a discretisation). On a lattice of states with
spacing ``delta`` each sample stands for the box of half-widths ``delta / 2`` around it. A
level ``c`` is certified when every sample ``x`` of ``{V <= c}`` outside the initial safe
set satisfies the decrease condition with a Lipschitz margin,

.. math::

    \Delta V(x) = V(\phi_\tau(x)) - V(x) < -\sum_k L_k(x)\, \delta_k / 2,

where ``L_k(x)`` is the local Lipschitz constant of ``Delta V`` along axis ``k``, estimated
(like the paper's gradient-based local constants) by the steeper of the secants to the two
lattice neighbours. A sample whose image leaves X (the map stops trajectories at X's edge)
fails, and its neighbours' margins are infinite; so the certified set is ``{V <= c}`` within
X, and it need not fit in X. The initial safe set, exempt from the check, is the goal box
together with the L-LQR ellipsoid (verified on the same true map): near the goal the margin,
of first order in the distance, cannot beat a decrease of second order.

**Training** grows the certified level set, on the cell centres (the training lattice) and the
true time-τ map, whose images and ``horizon`` τ-step trajectories are simulated once up front:

1. certify the level ``c_k`` on the training lattice, with the margins divided by the number
   of sub-cells per dimension (the margins the dense lattice will ask for);
2. the unlabelled states of the target set ``V <= growth * c_ref`` (``c_ref``: the larger of
   ``c_k`` and the initial set's largest V) whose trajectory enters the certified or the
   initial set join the RoA estimate (the labels only accumulate);
3. Adam steps on the balanced perceptron loss at the target level (RoA estimate inside, the
   rest of the target set outside) plus a Lagrangian penalty on the decrease condition over
   the RoA estimate, ``relu(Delta V + margin) / V``.

An iteration that loses certified training states is undone. The estimate is the largest
certified sublevel set of the best network on the dense lattice of sub-cell centres.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from rl_roa.baselines._common import (
    as_closed_loop,
    cells_inside,
    check_grid,
    difference_box,
    on_states,
)
from rl_roa.baselines.estimate import RoAEstimate
from rl_roa.grid import Grid

__all__ = ["lnn", "lyapunov_network", "lipschitz_margin", "certified_level"]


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


def lipschitz_margin(lattice: Grid, dv: np.ndarray) -> np.ndarray:
    """``sum_k L_k delta_k / 2`` at every sample of a lattice (its cell centres, C order).

    ``L_k`` is the steeper secant of ``dv`` to the two neighbours along axis ``k`` (one on a
    non-periodic face of X); an infinite ``dv`` (an image outside X) makes its neighbours'
    margins infinite.

    Parameters
    ----------
    lattice : Grid
        The samples are ``lattice.cell_centers()``.
    dv : ndarray, shape (lattice.n_cells,)
        ``V(phi(x)) - V(x)`` at the samples (``inf`` where unknown or failed).
    """
    d = np.asarray(dv, dtype=np.float64).reshape(lattice.shape)
    margin = np.zeros(lattice.shape)
    for k in range(lattice.ndim):
        steepest = np.zeros(lattice.shape)
        for shift in (1, -1):
            with np.errstate(invalid="ignore"):
                jump = np.abs(np.roll(d, shift, axis=k) - d)
            jump[np.isnan(jump)] = np.inf
            if not lattice.periodic[k]:  # the rolled-in face has no neighbour there
                edge = [slice(None)] * lattice.ndim
                edge[k] = 0 if shift == 1 else -1
                jump[tuple(edge)] = 0.0
            steepest = np.maximum(steepest, jump)
        # secant slope jump / delta_k times the half-width delta_k / 2
        margin += steepest / 2
    return margin.reshape(-1)


def certified_level(
    v: np.ndarray, dv: np.ndarray, margin: np.ndarray, exempt: np.ndarray, level_max: float
) -> float:
    """Largest ``c <= level_max`` with ``dv < -margin`` at every non-exempt sample of ``{v <= c}``.

    The samples are scanned in order of increasing ``v``; the level is the last one below
    the first violation (``level_max`` if there is none).
    """
    cand = np.flatnonzero(v <= level_max)
    order = cand[np.argsort(v[cand], kind="stable")]
    # V vanishes only at the goal, where no decrease can be asked for.
    tiny = 1e-12 * max(float(np.max(v[order])) if len(order) else 0.0, 1e-300)
    with np.errstate(invalid="ignore"):
        good = (dv[order] + margin[order] < 0) | exempt[order] | (v[order] <= tiny)
    if np.all(good):
        return float(level_max)
    first = int(np.argmin(good))
    return float(v[order[first - 1]]) if first > 0 else 0.0


def _pretrain_quadratic(net, p: np.ndarray, z, scale, steps: int, lr: float) -> dict:
    """Fit ``V`` to the quadratic ``e^T P e`` near the goal (its 20 % lowest training states)."""
    import torch

    pz = torch.as_tensor(p * np.outer(scale, scale))
    with torch.no_grad():
        vq = torch.einsum("ni,ij,nj->n", z, pz, z)
        near = vq <= torch.quantile(vq, 0.2)
        zn, target = z[near], vq[near] / vq[near].max()
        keep = target > 1e-9
        zn, target = zn[keep], target[keep]
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    loss = torch.zeros(())
    for _ in range(int(steps)):
        opt.zero_grad()
        loss = torch.mean((torch.log(net(zn)) - torch.log(target)) ** 2)
        loss.backward()
        opt.step()
    return {"log_mse": float(loss.detach())}


def _differences(grid: Grid, x: np.ndarray, goal: np.ndarray, scale: np.ndarray, ok=None):
    """Normalised differences to the goal (zero where ``ok`` is False)."""
    z = grid.wrap_difference(x - goal) / scale
    if ok is not None:
        z = np.where(ok[:, None], z, 0.0)
    return z


def lnn(
    system_or_map,
    grid: Grid,
    *,
    goal=None,
    goal_halfwidth=None,
    hidden: Sequence[int] = (32, 32),
    n_iterations: int = 20,
    steps_per_iteration: int = 40,
    batch_size: int = 1000,
    lr: float = 2e-3,
    growth: float = 1.5,
    horizon: int = 10,
    decrease_weight: float = 10.0,
    samples_per_cell: int | None = None,
    init: str = "lqr",
    pretrain_steps: int = 150,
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
    goal_halfwidth : array_like, shape (M,), optional
        Half-widths of the goal box, part of the initial safe set (default: the system's
        goal box, else one cell).
    hidden : sequence of int
        Network widths (default (32, 32); the paper's pendulum used (64, 64, 64)).
    n_iterations : int
        Growth iterations of the level set.
    steps_per_iteration : int
        Adam steps per iteration.
    batch_size : int
        States per step, half from each class.
    lr : float
        Adam learning rate.
    growth : float
        Target level ``growth * c`` of each iteration (> 1).
    horizon : int
        τ-steps simulated from every training state to label it.
    decrease_weight : float
        Lagrange multiplier of the decrease penalty.
    samples_per_cell : int, optional
        Samples per cell of the final certification lattice (default ``2**M``).
    init : {"lqr", "random"}
        ``"lqr"``: first fit V to the L-LQR quadratic (``pretrain_steps`` Adam steps on the
        log of V near the goal); ``"random"``: the network's initialisation.
    pretrain_steps : int
    seed : int
    num_threads : int, optional
        torch threads while training (restored afterwards); None leaves them alone.

    Returns
    -------
    RoAEstimate
        ``description`` holds the architecture, the initial safe set, the per-iteration
        training log (certified level and training coverage) and the final certification.

    Notes
    -----
    The initial safe set is the goal box together with the L-LQR estimate (its ellipsoid,
    verified along the true map on the same dense samples), the known safe set the paper's
    growth starts from.
    """
    import torch

    from rl_roa.baselines.llqr import llqr

    t0 = time.perf_counter()
    grid = check_grid(grid)
    if not growth > 1:
        raise ValueError(f"growth must be > 1, got {growth}")
    if int(horizon) < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    if init not in ("lqr", "random"):
        raise ValueError(f"init must be 'lqr' or 'random', got {init!r}")
    cl = as_closed_loop(system_or_map, grid, goal=goal)
    p0, e0 = cl.propagations, cl.evaluations
    m = grid.ndim
    spc = 2**m if samples_per_cell is None else int(samples_per_cell)
    s = int(round(spc ** (1.0 / m)))
    if s < 1 or s**m != spc:
        raise ValueError(f"samples_per_cell must be s**{m} for an integer s >= 1, got {spc}")
    if goal_halfwidth is None:
        box = getattr(getattr(system_or_map, "system", None), "goal", None)
        goal_halfwidth = getattr(box, "halfwidth", grid.width)
    halfwidth = np.broadcast_to(np.asarray(goal_halfwidth, dtype=np.float64), (m,))
    lo, hi = difference_box(grid, cl.goal)
    scale = (hi - lo) / 2
    quad = llqr(cl, grid, samples_per_cell=spc)
    p_lqr, c_lqr = np.asarray(quad.description["P"]), float(quad.level)

    def initial_set(x: np.ndarray) -> np.ndarray:
        e = grid.wrap_difference(x - cl.goal)
        in_ellipse = np.einsum("ni,ij,nj->n", e, p_lqr, e) <= c_lqr
        return in_ellipse | np.all(np.abs(e) <= halfwidth, axis=1)

    old_threads = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(int(num_threads))
    try:
        torch.manual_seed(int(seed))
        gen = np.random.default_rng(seed)
        net = lyapunov_network(m, hidden, seed=seed)

        def V(e: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                z = torch.as_tensor(np.asarray(e, dtype=np.float64) / scale)
                return net(z).numpy()

        # Training data: cell centres, their images and trajectories (one simulation).
        x = grid.cell_centers()
        exempt = initial_set(x)
        traj, alive = [], []
        y, ok = x, np.ones(len(x), bool)
        for _ in range(int(horizon)):
            nxt = y.copy()
            idx = np.flatnonzero(ok)
            if len(idx):
                nxt[idx] = cl.map(y[idx])
            ok = ok & grid.contains(nxt) & np.all(np.isfinite(nxt), axis=1)
            y = nxt
            traj.append(torch.as_tensor(_differences(grid, y, cl.goal, scale, ok)))
            alive.append(ok.copy())
        z = torch.as_tensor(_differences(grid, x, cl.goal, scale))
        z1, ok1 = traj[0], alive[0]
        pretrain = {}
        if init == "lqr":
            pretrain = _pretrain_quadratic(net, p_lqr, z, scale, pretrain_steps, lr)

        def train_state():
            """V, Delta V (inf where the image left X), margins and certified level."""
            with torch.no_grad():
                v, v1 = net(z).numpy(), net(z1).numpy()
            dv = np.where(ok1, v1 - v, np.inf)
            # The margin the dense lattice will ask for: it shrinks with the spacing.
            margin = lipschitz_margin(grid, dv) / s
            return v, dv, margin, certified_level(v, dv, margin, exempt, np.inf)

        log: list[dict] = []
        roa_estimate = exempt.copy()
        best_state, best_cov = None, -1.0
        for it in range(int(n_iterations) + 1):
            v, dv, margin, c = train_state()
            cov = float(np.mean(v <= c)) if c > 0 else 0.0
            log.append({"iteration": it, "level": c, "train_coverage": cov})
            if cov > best_cov:
                best_cov = cov
                best_state = {k: t.detach().clone() for k, t in net.state_dict().items()}
            elif cov < best_cov:
                # Grow from the best network: a step that lost certified states is undone.
                net.load_state_dict(best_state)
                v, dv, margin, c = train_state()
            if it == int(n_iterations):
                break
            # Labels: the certified set, and the gap states whose trajectory enters it.
            # The known safe set: the certified one and the initial one (V up to c_ref).
            c_ref = max(c, float(np.max(v[exempt])) if np.any(exempt) else 0.0)
            target = growth * c_ref if c_ref > 0 else float(np.quantile(v, 0.01))
            gap = np.flatnonzero((v <= target) & ~roa_estimate)
            with torch.no_grad():
                for zt, at in zip(traj, alive, strict=True):
                    entered = (net(zt[gap]).numpy() <= c) | initial_set(
                        cl.goal + zt[gap].numpy() * scale
                    )
                    roa_estimate[gap] |= at[gap] & entered
            roa_estimate |= v <= c
            in_target = (v <= target) | roa_estimate
            # Inside: the RoA estimate where the decrease holds with its margin; a state of it
            # that fails the margin belongs outside, or it caps the certified level.
            inside = roa_estimate & ((dv + margin < 0) | exempt)
            pos = np.flatnonzero(in_target & inside)
            neg = np.flatnonzero(in_target & ~inside)
            margin = np.minimum(margin, 1e300)
            # A fresh optimiser each iteration: Adam's momentum from the previous target set
            # would otherwise keep moving V after the loss has reached zero.
            opt = torch.optim.Adam(net.parameters(), lr=lr)
            loss = torch.zeros((), dtype=torch.float64)
            half = max(1, int(batch_size) // 2)
            for _ in range(int(steps_per_iteration)):
                opt.zero_grad()
                loss = torch.zeros((), dtype=torch.float64)
                # Balanced classes: each side weighs one half, whatever its size.
                if len(pos):
                    bp = pos[gen.integers(0, len(pos), min(half, len(pos)))]
                    vx = net(z[bp])
                    loss = loss + 0.5 * torch.relu(vx / target - 1.0).mean()
                    # The decrease condition, relative to V(x), on the RoA estimate.
                    dec = ok1[bp] & ~exempt[bp]
                    if np.any(dec):
                        bd = torch.as_tensor(np.flatnonzero(dec))
                        vy = net(z1[bp[dec]])
                        excess = torch.relu(vy - vx[bd] + torch.as_tensor(margin[bp[dec]]))
                        loss = loss + decrease_weight * (excess / vx[bd].detach()).mean()
                if len(neg):
                    bn = neg[gen.integers(0, len(neg), min(half, len(neg)))]
                    loss = loss + 0.5 * torch.relu(1.0 - net(z[bn]) / target).mean()
                loss.backward()
                opt.step()
            log[-1]["loss"] = float(loss.detach())
            log[-1]["labelled_safe"] = int(np.count_nonzero(roa_estimate))
        net.load_state_dict(best_state)
        level, cert = _certify_dense(V, cl, grid, s, initial_set)
        points = grid.sub_cell_points(spc)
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
            "initial_set": {
                "goal_halfwidth": halfwidth.tolist(),
                "P": p_lqr.tolist(),
                "level": c_lqr,
            },
            "n_iterations": int(n_iterations),
            "steps_per_iteration": int(steps_per_iteration),
            "batch_size": int(batch_size),
            "horizon": int(horizon),
            "growth": float(growth),
            "init": init,
            "pretrain": pretrain,
            "training_log": log,
            **cert,
            "samples_per_cell": spc,
        },
        propagations=cl.propagations - p0,
        seconds=time.perf_counter() - t0,
        evaluations=cl.evaluations - e0,
        checked=cert["checked"],
    )


def _certify_dense(V, cl, grid: Grid, s: int, initial_set) -> tuple[float, dict]:
    """The certified level of ``V`` on the lattice of ``s**M`` sub-cells per cell, inside X.

    Only the samples below the box level and their lattice neighbours are mapped.
    """
    fine = Grid(grid.lower, grid.upper, tuple(np.asarray(grid.shape) * s), grid.periodic)
    x = fine.cell_centers()
    v = V(grid.wrap_difference(x - cl.goal))
    idx = np.arange(len(x))
    dv = np.full(len(x), np.inf)
    if len(idx):
        y = cl.map(x[idx])
        ok = grid.contains(y) & np.all(np.isfinite(y), axis=1)
        vy = np.full(len(idx), np.inf)
        if np.any(ok):
            vy[ok] = V(grid.wrap_difference(y[ok] - cl.goal))
        dv[idx] = vy - v[idx]
    margin = lipschitz_margin(fine, dv)
    exempt = initial_set(x)
    level = certified_level(v, dv, margin, exempt, np.inf)
    below = v <= level
    with np.errstate(invalid="ignore"):
        worst = np.where(below & ~exempt, dv + margin, -np.inf)
    return level, {
        "limited_by": "decrease" if level < np.inf else "none",
        "checked": len(idx),
        "lattice": list(fine.shape),
        "max_decrease_with_margin": float(np.max(worst)) if np.any(below) else None,
    }
