// Mirrors gateway/estimation/least_squares.py for n <= 3 unknowns: the normal equations, the
// smallest eigenvalue (sigma_min) and the damped solve of De Luca et al. (11), the same operations
// in the same order (the parity tests compare to the last bit). Used by observer (12)
// (observer.hpp) and the fused estimators (fused.hpp). Plain C++: no Python.
#pragma once

#include <algorithm>
#include <cmath>

namespace elastic_hil::gateway {

constexpr double kPi = 3.141592653589793;  // math.pi

// N = T^T T, b = T^T r of an m x n T (row-major, Tr[i * n + j]); normal_equations
inline void normal_equations(const double* T, const double* r, int m, int n, double N[3][3], double b[3]) {
  if (n == 3 && m == 3) {  // unrolled as in Python (the association order matters to the last bit)
    const double a = T[0], bb = T[1], c = T[2], d = T[3], e = T[4], f = T[5], g = T[6], h = T[7], i = T[8];
    const double r0 = r[0], r1 = r[1], r2 = r[2];
    const double n01 = a * bb + d * e + g * h, n02 = a * c + d * f + g * i, n12 = bb * c + e * f + h * i;
    N[0][0] = a * a + d * d + g * g; N[0][1] = n01; N[0][2] = n02;
    N[1][0] = n01; N[1][1] = bb * bb + e * e + h * h; N[1][2] = n12;
    N[2][0] = n02; N[2][1] = n12; N[2][2] = c * c + f * f + i * i;
    b[0] = a * r0 + d * r1 + g * r2;
    b[1] = bb * r0 + e * r1 + h * r2;
    b[2] = c * r0 + f * r1 + i * r2;
    return;
  }
  for (int i = 0; i < n; ++i) {
    b[i] = 0.0;
    for (int j = 0; j < n; ++j) N[i][j] = 0.0;
  }
  for (int row = 0; row < m; ++row) {
    const double* t = T + row * n;
    const double ri = r[row];
    for (int i = 0; i < n; ++i) {
      const double ti = t[i];
      b[i] += ti * ri;
      for (int j = i; j < n; ++j) N[i][j] += ti * t[j];
    }
  }
  for (int i = 0; i < n; ++i)
    for (int j = 0; j < i; ++j) N[i][j] = N[j][i];
}

// smallest eigenvalue of a symmetric PSD n x n matrix, n <= 3 (Smith's trigonometric solution); smallest_eigenvalue_sym
inline double smallest_eigenvalue_sym(const double N[3][3], int n) {
  if (n == 1) return N[0][0];
  if (n == 2) {
    const double a = N[0][0], b = N[0][1], c = N[1][1];
    const double lam_max = 0.5 * (a + c) + std::hypot(0.5 * (a - c), b);
    const double det = a * c - b * b;
    return lam_max > 0.0 ? det / lam_max : 0.0;
  }
  const double a00 = N[0][0], a01 = N[0][1], a02 = N[0][2], a11 = N[1][1], a12 = N[1][2], a22 = N[2][2];
  const double p1 = a01 * a01 + a02 * a02 + a12 * a12;
  if (p1 == 0.0) return std::min(a00, std::min(a11, a22));
  const double m = (a00 + a11 + a22) / 3.0;
  const double d0 = a00 - m, d1 = a11 - m, d2 = a22 - m;
  const double p = std::sqrt((d0 * d0 + d1 * d1 + d2 * d2 + 2.0 * p1) / 6.0);
  const double det = d0 * (d1 * d2 - a12 * a12) - a01 * (a01 * d2 - a12 * a02) + a02 * (a01 * a12 - d1 * a02);
  const double h = std::max(-1.0, std::min(1.0, det / (2.0 * p * p * p)));
  const double phi = std::acos(h) / 3.0;
  return m + 2.0 * p * std::cos(phi + 2.0 * kPi / 3.0);
}

// x with (N + shift I) x = b by the adjugate; solve_sym
inline void solve_sym(const double N[3][3], const double b[3], double shift, int n, double x[3]) {
  if (n == 1) {
    x[0] = b[0] / (N[0][0] + shift);
    return;
  }
  if (n == 2) {
    const double a = N[0][0] + shift, c = N[1][1] + shift, o = N[0][1];
    const double det = a * c - o * o;
    x[0] = (c * b[0] - o * b[1]) / det;
    x[1] = (a * b[1] - o * b[0]) / det;
    return;
  }
  const double a00 = N[0][0] + shift, a11 = N[1][1] + shift, a22 = N[2][2] + shift;
  const double a01 = N[0][1], a02 = N[0][2], a12 = N[1][2];
  const double c00 = a11 * a22 - a12 * a12, c01 = a02 * a12 - a01 * a22, c02 = a01 * a12 - a02 * a11;
  const double c11 = a00 * a22 - a02 * a02, c12 = a01 * a02 - a00 * a12, c22 = a00 * a11 - a01 * a01;
  const double det = a00 * c00 + a01 * c01 + a02 * c02;
  const double b0 = b[0], b1 = b[1], b2 = b[2];
  x[0] = (c00 * b0 + c01 * b1 + c02 * b2) / det;
  x[1] = (c01 * b0 + c11 * b1 + c12 * b2) / det;
  x[2] = (c02 * b0 + c12 * b1 + c22 * b2) / det;
}

// (11) for a T_A of m <= 3 columns (row-major 3 x m): x from the damped least squares of
// least_squares.py (damped by threshold^2 where sigma_min < threshold); false where x or sigma_min
// is not finite
inline bool damped_least_squares_3(const double* T, const double* r, int m, double threshold, double x[3],
                                   double& smin, bool& singular) {
  double N[3][3], b[3];
  normal_equations(T, r, 3, m, N, b);
  smin = std::sqrt(std::max(smallest_eigenvalue_sym(N, m), 0.0));
  singular = smin < threshold;
  solve_sym(N, b, singular ? threshold * threshold : 0.0, m, x);
  double s = 0.0;
  for (int j = 0; j < m; ++j) s += x[j];
  return std::isfinite(smin) && std::isfinite(s);
}

}  // namespace elastic_hil::gateway
