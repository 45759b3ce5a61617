"""The regressor filter of (K3): F(s) = 1 / (s + a)^5, one per signal, discretized exactly.

Every regressor of (K3) (docs/estimators.md section 4; stiffness.py) is a state of this filter:
x_(j+1) = s^j F u for j = 0..4 in companion form, so s^(p+3) F theta for p = 1 is still a state
(strictly proper, no feed-through: a biproper output would add the zero-order hold's jump
u_k - u_(k-1) to the sample). The input is held over the period (ZOH):

    x_(i+1) = Ad x_i + Bd u_i

and ``stationary_variance`` gives what white sensor noise leaves in one of its outputs, the N of
(K4)'s energy test.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

FILTER_ORDER = 5  # all outputs needed (up to s^4 F theta) are states: strictly proper, no feed-through


@dataclass(frozen=True)
class RegressorFilter:
    """The discrete (ZOH) form of F(s) = 1 / (s + a)^5 in companion form x' = A x + e_5 u: x_(j+1) is
    s^j F u (j = 0..4) and s^5 F u = u - c x."""

    Ad: np.ndarray  # 5 x 5
    Bd: np.ndarray  # 5
    c: np.ndarray  # the characteristic polynomial's coefficients binom(5, k) a^(5 - k), k = 0..4
    a_rad_s: float

    def output_row(self, j: int) -> tuple[np.ndarray, float]:
        """(row, feed-through) of s^j F: the state row and the input's direct gain."""
        if j < FILTER_ORDER:
            return np.eye(FILTER_ORDER)[j], 0.0
        return -self.c, 1.0


def regressor_filter(a_rad_s: float, period_s: float) -> RegressorFilter:
    """F(s) = 1 / (s + a)^5 of (K3), discretized exactly with the input held over the period (ZOH)."""
    c = np.array([math.comb(FILTER_ORDER, k) * a_rad_s ** (FILTER_ORDER - k) for k in range(FILTER_ORDER)])
    A = np.zeros((FILTER_ORDER, FILTER_ORDER))
    A[:-1, 1:] = np.eye(FILTER_ORDER - 1)
    A[-1] = -c
    M = np.zeros((FILTER_ORDER + 1, FILTER_ORDER + 1))
    M[:FILTER_ORDER, :FILTER_ORDER] = A
    M[FILTER_ORDER - 1, FILTER_ORDER] = 1.0
    E = expm(M * period_s)
    return RegressorFilter(E[:FILTER_ORDER, :FILTER_ORDER], E[:FILTER_ORDER, FILTER_ORDER].copy(), c, a_rad_s)


def stationary_variance(f: RegressorFilter, j: int, sigma: float, period_s: float) -> float:
    """Variance of s^j F u for white u of variance sigma^2 per sample: sigma^2 times the sum of the
    squared impulse response (to 40 / a, where it is below 1e-12 of its peak; the discrete Lyapunov
    equation is ill conditioned here: the states' scales span a^4)."""
    row, ff = f.output_row(j)
    x, total = f.Bd.copy(), ff**2
    for _ in range(int(math.ceil(40.0 / f.a_rad_s / period_s))):
        total += float(row @ x) ** 2
        x = f.Ad @ x
    return sigma**2 * total
