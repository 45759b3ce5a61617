"""Damped least squares for the small systems of observer (12), in plain floats.

(11) solves y2' - W_A = T_A q'' for q'' with T_A a 3 x n matrix (n <= 3 observed joints). Through
numpy each call on a 3-vector has a fixed overhead larger than the arithmetic, and an SVD of a
3 x 3 matrix more still; in plain Python floats the whole solve costs less than one SVD. Both paths use
the normal equations N = T^T T:

- sigma_min(T)^2 is N's smallest eigenvalue: closed form for n = 1, 2 and the trigonometric
  solution of the characteristic cubic for n = 3 (Smith, CACM 4(4), 1961). Its absolute error is
  about eps * sigma_max^2, so sigma_min is exact to ~1e-15 away from a singularity and to
  sqrt(eps) sigma_max (~3e-8 m here) at one, far below any useful threshold.
- the Tikhonov-damped pseudo-inverse V diag(s / (s^2 + lambda^2)) U^T equals
  (N + lambda^2 I)^-1 T^T, solved by the adjugate. Squaring T's condition number costs nothing here:
  above the threshold cond(N) = (sigma_max / sigma_min)^2 stays below ~1e4.
"""

from __future__ import annotations

import math

Matrix = list[list[float]]


def normal_equations(T: Matrix, r: list[float]) -> tuple[Matrix, list[float]]:
    """(T^T T, T^T r) of an m x n row-major T."""
    n = len(T[0])
    if n == 3 and len(T) == 3:  # the 3-axis sensor on three joints, every cycle: unrolled
        (a, b, c), (d, e, f), (g, h, i) = T
        r0, r1, r2 = r
        n01, n02, n12 = a * b + d * e + g * h, a * c + d * f + g * i, b * c + e * f + h * i
        return ([[a * a + d * d + g * g, n01, n02], [n01, b * b + e * e + h * h, n12],
                 [n02, n12, c * c + f * f + i * i]],
                [a * r0 + d * r1 + g * r2, b * r0 + e * r1 + h * r2, c * r0 + f * r1 + i * r2])
    N = [[0.0] * n for _ in range(n)]
    b = [0.0] * n
    for row, ri in zip(T, r):
        for i in range(n):
            ti = row[i]
            b[i] += ti * ri
            Ni = N[i]
            for j in range(i, n):
                Ni[j] += ti * row[j]
    for i in range(n):
        for j in range(i):
            N[i][j] = N[j][i]
    return N, b


def smallest_eigenvalue_sym(N: Matrix) -> float:
    """The smallest eigenvalue of a symmetric positive semi-definite n x n matrix, n <= 3."""
    n = len(N)
    if n == 1:
        return N[0][0]
    if n == 2:
        a, b, c = N[0][0], N[0][1], N[1][1]
        lam_max = 0.5 * (a + c) + math.hypot(0.5 * (a - c), b)
        det = a * c - b * b
        # det / lam_max avoids the cancellation of 0.5 (a + c) - hypot(..) near a singularity
        return det / lam_max if lam_max > 0.0 else 0.0
    if n != 3:
        raise ValueError(f"smallest_eigenvalue_sym handles n <= 3, got n = {n}")
    a00, a01, a02, a11, a12, a22 = N[0][0], N[0][1], N[0][2], N[1][1], N[1][2], N[2][2]
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    if p1 == 0.0:
        return min(a00, a11, a22)
    m = (a00 + a11 + a22) / 3.0
    d0, d1, d2 = a00 - m, a11 - m, a22 - m
    p = math.sqrt((d0 * d0 + d1 * d1 + d2 * d2 + 2.0 * p1) / 6.0)
    # det((N - m I) / p) / 2, the cosine of three times the angle of the roots on their circle
    det = d0 * (d1 * d2 - a12 * a12) - a01 * (a01 * d2 - a12 * a02) + a02 * (a01 * a12 - d1 * a02)
    h = max(-1.0, min(1.0, det / (2.0 * p * p * p)))
    phi = math.acos(h) / 3.0
    return m + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)


def solve_sym(N: Matrix, b: list[float], shift: float) -> list[float]:
    """x with (N + shift I) x = b, N symmetric n x n (n <= 3), by the adjugate."""
    n = len(N)
    if n == 1:
        return [b[0] / (N[0][0] + shift)]
    if n == 2:
        a, c, o = N[0][0] + shift, N[1][1] + shift, N[0][1]
        det = a * c - o * o
        return [(c * b[0] - o * b[1]) / det, (a * b[1] - o * b[0]) / det]
    a00, a11, a22 = N[0][0] + shift, N[1][1] + shift, N[2][2] + shift
    a01, a02, a12 = N[0][1], N[0][2], N[1][2]
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    b0, b1, b2 = b
    return [(c00 * b0 + c01 * b1 + c02 * b2) / det,
            (c01 * b0 + c11 * b1 + c12 * b2) / det,
            (c02 * b0 + c12 * b1 + c22 * b2) / det]


def damped_least_squares(T: Matrix, r: list[float], sigma_threshold: float) -> tuple[list[float], float, bool]:
    """(x, sigma_min(T), singular): x = T^+ r while sigma_min >= sigma_threshold, else the
    Tikhonov-damped (T^T T + sigma_threshold^2 I)^-1 T^T r, bounded by |r| / (2 sigma_threshold)."""
    N, b = normal_equations(T, r)
    sigma_min = math.sqrt(max(smallest_eigenvalue_sym(N), 0.0))
    singular = sigma_min < sigma_threshold
    return solve_sym(N, b, sigma_threshold * sigma_threshold if singular else 0.0), sigma_min, singular
