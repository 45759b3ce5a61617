// Mirrors gateway/control/controllers.py FrictionCompensation: Albu-Schaeffer's motor friction (4),
// smoothed, compensated on the estimate, operation for operation (tests/parity/test_native_parity.py).
// Plain C++: no Python.
#pragma once

#include "types.hpp"

#include <cmath>
#include <initializer_list>

namespace elastic_hil::gateway {

class FrictionCompensation {
 public:
  FrictionCompensation() = default;

  // per joint: coulomb c, torque_coeff a, viscous v (robot_model.description.Friction), K the
  // nominal joint stiffness; velocity_band: tanh's smoothing of sign(theta')
  FrictionCompensation(int n, const Vec& coulomb, const Vec& torque_coeff, const Vec& viscous, const Vec& K,
                       double velocity_band)
      : n_(n), band_(velocity_band) {
    for (const Vec* a : {&coulomb, &torque_coeff, &viscous, &K}) need(*a, n, "friction parameter");
    fc_ = coulomb; fa_ = torque_coeff; fv_ = viscous; K_ = K;
  }

  // (4), smoothed: tau_F = (c + a |K (theta - q)|) tanh(theta' / band) + v theta', on xi = (theta, q, theta', q')
  void apply(const Vec& xi, Vec& out) const {
    const int n = n_;
    for (int i = 0; i < n; ++i) {
      const double w = xi[2 * n + i], th = xi[i], qq = xi[n + i];
      out[i] = (fc_[i] + fa_[i] * std::abs(K_[i] * (th - qq))) * std::tanh(w / band_) + fv_[i] * w;
    }
  }

 private:
  int n_ = 0;
  double band_ = 1.0;
  Vec fc_, fa_, fv_, K_;
};

}  // namespace elastic_hil::gateway
