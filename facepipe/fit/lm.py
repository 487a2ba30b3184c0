"""Levenberg-Marquardt on the fit's objective (paper §3.3: ``δp = −(JᵀJ + εI)⁻¹Jᵀr``).

In the scaled parameters z = x / D (``objective.typical_scales``) the step is
``δz = −(D A D + ε·mean(diag(D A D))·I)⁻¹ D b`` with A = JᵀJ, b = Jᵀr (plus the priors'
and landmarks' terms). A trial step that lowers the cost is accepted (ε /= 3) and the
normal equations come with its evaluation; a rejected step (ε *= 4) solves again with the
JᵀJ/Jᵀr of the current point, it does not recompute them. Bounds (``objective.bounds``)
are kept by projecting the trial point and freezing the parameters that sit on a bound
with the step pointing out. A non-finite or exploding trial cost (NaN pixels, vertices
behind the camera) counts as a rejection and is recorded; the best point is always kept.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from facepipe.render import Params


@dataclass
class LMTrace:
    """cost per accepted iteration, number of evaluations, rejections, non-finite trials and
    the reason the run stopped."""

    costs: list = field(default_factory=list)
    evaluations: int = 0
    rejected: int = 0
    nonfinite: int = 0
    stop: str = ""
    seconds: float = 0.0


def _solve(A, b, mu):
    n = b.size
    damp = mu * max(float(np.mean(np.diag(A))), 1e-12)
    M = A + damp * np.eye(n)
    try:
        return -np.linalg.solve(M, b)
    except np.linalg.LinAlgError:
        return -np.linalg.lstsq(M, b, rcond=None)[0]


def levenberg_marquardt(evaluate, params: Params, columns: np.ndarray, scales: np.ndarray, lower: np.ndarray,
                        upper: np.ndarray, max_iter: int = 10, rtol: float = 1e-4, mu0: float = 1e-3,
                        max_reject: int = 6, explode: float = 1e3, start=None):
    """Minimise ``evaluate(params, columns, jac=True) -> Evaluation`` over ``columns``.

    Returns (best Params, its Evaluation, LMTrace). ``start``: an Evaluation at ``params``
    with these columns, when the caller has one. Stops after ``max_iter`` accepted or
    rejected trials, when an accepted step lowers the cost by less than ``rtol`` (relative),
    or after ``max_reject`` rejections in a row.
    """
    t0 = time.perf_counter()
    cols = np.asarray(columns, np.int64)
    tr = LMTrace()
    cur = start if start is not None else evaluate(params, cols)
    tr.evaluations += start is None
    if not np.isfinite(cur.cost):
        tr.stop, tr.nonfinite = "non-finite cost at the start", 1
        tr.seconds = time.perf_counter() - t0
        return params, cur, tr
    tr.costs.append(cur.cost)
    x = params.to_vector()
    d = scales[cols]
    mu, rejects = mu0, 0
    for _ in range(max_iter):
        A = cur.A * np.outer(d, d)
        b = cur.b * d
        free = np.ones(cols.size, bool)
        for _pass in range(2):                      # freeze parameters pushed against a bound
            dz = np.zeros(cols.size)
            dz[free] = _solve(A[np.ix_(free, free)], b[free], mu)
            xt = x.copy()
            xt[cols] = np.clip(x[cols] + dz * d, lower[cols], upper[cols])
            at = ((xt[cols] <= lower[cols]) & (dz < 0)) | ((xt[cols] >= upper[cols]) & (dz > 0))
            if not (at & free).any():
                break
            free &= ~at
        if not np.any(xt[cols] != x[cols]):
            tr.stop = "step is zero (all parameters at bounds)"
            break
        pt = params.from_vector(xt)
        try:
            trial = evaluate(pt, cols)
        except (FloatingPointError, np.linalg.LinAlgError):
            trial = None
        tr.evaluations += 1
        bad = trial is None or not np.isfinite(trial.cost) or not np.isfinite(trial.A).all() \
            or trial.cost > explode * max(cur.cost, 1e-12)
        if bad:
            tr.nonfinite += 1
        if not bad and trial.cost < cur.cost:
            gain = (cur.cost - trial.cost) / max(cur.cost, 1e-300)
            x, params, cur = xt, pt, trial
            tr.costs.append(cur.cost)
            mu, rejects = max(mu / 3, 1e-7), 0
            if gain < rtol:
                tr.stop = f"relative decrease {gain:.2g} < {rtol:g}"
                break
        else:
            tr.rejected += 1
            rejects += 1
            mu *= 4
            if rejects >= max_reject:
                tr.stop = f"{rejects} rejected steps in a row"
                break
    else:
        tr.stop = f"{max_iter} iterations"
    tr.seconds = time.perf_counter() - t0
    return params, cur, tr


def gauss_newton_step(renderer, params: Params, target: np.ndarray, mask: np.ndarray | None = None,
                      active: np.ndarray | None = None, damping: float = 1e-3):
    """One damped Gauss-Newton step dp = -(JtJ + damping diag(JtJ))^-1 Jtr on the ``active``
    parameter indices (default all), moved here from ``Renderer`` (the optimiser belongs to
    the fit). Returns (new Params, cost at ``params``): the squared residual over ``mask``
    (default all pixels), background model pixels counting with residual -target (so
    shrinking the face off the target does not lower the cost)."""
    JtJ, Jtr, _ = ne = renderer.jacobian(params, target, mask)
    outside = ~ne.used if mask is None else np.asarray(mask, bool) & ~ne.used
    cost = ne.rtr + float(np.square(np.asarray(target)[outside], dtype=np.float64).sum())   # only those pixels in float64
    if not (np.isfinite(cost) and np.isfinite(JtJ).all()):   # e.g. a wild step put vertices behind the camera
        return params, np.inf
    idx = np.arange(Jtr.size) if active is None else np.asarray(active)
    A = JtJ[np.ix_(idx, idx)]
    A = A + damping * np.diag(np.diag(A)) + 1e-12 * np.eye(idx.size) * max(np.trace(A), 1.0)
    x = params.to_vector()
    x[idx] -= np.linalg.solve(A, Jtr[idx])
    return params.from_vector(x), cost
