"""The CBF filter as an exact quadratic program with one half-space and optional box bounds.

Solves::

    min_u  sum_i w_i (u_i - n_i)^2    s.t.  g^T u >= b,   lo <= u <= hi

with diagonal positive weights ``w``. For S = {h >= 0} the CBF condition is ``g^T u >= -alpha h``,
so ``b = -alpha h`` (DESIGN.md correction 5: the paper's sign is flipped).

Method: the KKT conditions give ``u(lam) = clip(n + lam * g / w, lo, hi)`` for a multiplier ``lam >= 0``,
and ``phi(lam) = g^T u(lam)`` is piecewise linear and nondecreasing with breakpoints where a coordinate
enters or leaves its bounds. If ``phi(0) >= b`` the constraint is inactive; otherwise the optimum is at
the ``lam`` with ``phi(lam) = b``, found exactly by a binary search over the sorted breakpoints and a
linear solve on the bracketing segment. If even ``lam -> inf`` cannot reach ``b`` the problem is
infeasible, and the answer is the bounded action that increases ``g^T u`` most (its maximizer over the
box, with zero-gradient coordinates kept at the clipped nominal).

Everything runs on Python floats (for 6 coordinates that is faster than numpy's per-call overhead), in the
scalar-loop source of :func:`safeset._kernels.qp_box` that the numba filter compiles.
"""

from __future__ import annotations

import enum
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safeset import _kernels as _k


class QPStatus(enum.StrEnum):
    """Outcome of the box QP (a ``str``, so ``status == "active"`` holds), in the order of the codes of
    :func:`safeset._kernels.qp_box`."""

    INACTIVE = "inactive"  # u is the clipped nominal
    ACTIVE = "active"  # u is on the half-space
    INFEASIBLE = "infeasible"  # no bounded u satisfies it; u maximizes g^T u
    NO_GRADIENT = "no_gradient"  # g = 0 (or too small to step); u is the clipped nominal


_INF = math.inf
_STATUS: tuple[QPStatus, ...] = tuple(QPStatus)


def _floats(name: str, x: ArrayLike | float, n: int, allow_inf: bool = False) -> list[float]:
    """``x`` ([n], or a scalar broadcast to n) as Python floats; NaN (and inf unless allowed) rejected."""
    try:
        if isinstance(x, np.ndarray):
            v = [float(x)] * n if x.ndim == 0 else x.tolist()
        elif isinstance(x, (int, float, np.generic)):
            v = [float(x)] * n
        else:
            v = [float(e) for e in x]  # type: ignore[union-attr]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be {n} numbers or a scalar, got {x!r}") from exc
    if len(v) != n or not all(isinstance(e, (int, float)) for e in v):
        raise ValueError(f"{name} must have shape ({n},), got {np.shape(x)}")
    if any(e != e for e in v) or (not allow_inf and not all(math.isfinite(e) for e in v)):
        raise ValueError(f"{name} contains NaN{'' if allow_inf else ' or inf'}: {v}")
    return v


def check_bounds(n: int, weights: ArrayLike | None, u_min: ArrayLike | float | None,
                 u_max: ArrayLike | float | None,
                 ) -> tuple[list[float] | None, list[float] | None, list[float] | None]:
    """Validate weights (finite, > 0) and bounds (u_min <= u_max, +-inf allowed); return Python lists."""
    w = lo = hi = None
    if weights is not None:
        w = _floats("weights", weights, n)
        if not all(e > 0 for e in w):
            raise ValueError(f"weights must be > 0, got {w}")
    if u_min is not None:
        lo = _floats("u_min", u_min, n, allow_inf=True)
        if _INF in lo:
            raise ValueError(f"u_min must not be +inf, got {lo}")
    if u_max is not None:
        hi = _floats("u_max", u_max, n, allow_inf=True)
        if -_INF in hi:
            raise ValueError(f"u_max must not be -inf, got {hi}")
    if lo is not None and hi is not None and any(a > c for a, c in zip(lo, hi, strict=True)):
        raise ValueError(f"u_min must be <= u_max, got u_min={lo}, u_max={hi}")
    return w, lo, hi


def solve_cbf_qp(
    u_nom: ArrayLike,  # [n]
    g: ArrayLike,  # [n]
    b: float,
    *,
    weights: ArrayLike | None = None,  # [n]
    u_min: ArrayLike | None = None,  # [n] or scalar
    u_max: ArrayLike | None = None,  # [n] or scalar
) -> tuple[NDArray[np.float64], float, QPStatus]:
    """Exact solution of ``min ||u - u_nom||^2_W  s.t.  g^T u >= b, u_min <= u <= u_max``.

    Args:
        u_nom: [n] nominal action.
        g: [n] constraint row.
        b: right-hand side (``-alpha * h`` for the CBF filter).
        weights: [n] diagonal of W, > 0 (default ones).
        u_min: [n] or scalar lower bounds (-inf allowed), default none.
        u_max: [n] or scalar upper bounds (+inf allowed), default none.

    Returns:
        (u [n] the filtered action, the multiplier lam >= 0 of the half-space (inf when infeasible, 0 when
        inactive), the :class:`QPStatus`).
    """
    un = _floats("u_nom", u_nom, len(np.ravel(u_nom)) if np.ndim(u_nom) == 1 else -1)
    n = len(un)
    ga = _floats("g", g, n)
    if not math.isfinite(b):
        raise ValueError(f"b must be finite, got {b}")
    w, lo, hi = check_bounds(n, weights, u_min, u_max)
    u = [0.0] * n
    lam, code = _k.qp_box(un, ga, float(b), w or [1.0] * n, lo or [-_INF] * n, hi or [_INF] * n, u, [0.0] * n,
                          [0.0] * (2 * n + 1), [0.0] * (2 * n + 1))
    return np.array(u), lam, _STATUS[code]
