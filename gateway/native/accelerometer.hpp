// Mirrors robot_model/accelerometer.py (AccelerometerKinematics.jacobians): De Luca et al. (10)'s
// kinematics of the link-mounted accelerometer on Pinocchio's C++ API, shared by observer (12)
// (observer.hpp) and the fused estimators (fused.hpp). Plain C++: no Python.
#pragma once

#include "types.hpp"

#include <pinocchio/algorithm/frames.hpp>
#include <pinocchio/algorithm/jacobian.hpp>
#include <pinocchio/algorithm/kinematics.hpp>
#include <pinocchio/multibody/data.hpp>
#include <pinocchio/multibody/model.hpp>

namespace elastic_hil::gateway {

// (10)'s kinematics at (q, q'): W_A (the sensor frame's classical acceleration at q'' = 0 less gravity,
// in the sensor frame) and J (the frame's LOCAL Jacobian, whose linear rows are T_A); observer (12) and
// the fused estimators both take them from here
inline void accelerometer_kinematics(const pinocchio::Model& model, pinocchio::Data& data, pinocchio::FrameIndex frame,
                                     const Eigen::Vector3d& gravity, const Vec& q, const Vec& dq, const Vec& zero,
                                     pinocchio::Data::Matrix6x& J, Eigen::Vector3d& W) {
  pinocchio::forwardKinematics(model, data, q, dq, zero);
  pinocchio::updateFramePlacement(model, data, frame);
  const auto R = data.oMf[frame].rotation();
  W = pinocchio::getFrameClassicalAcceleration(model, data, frame, pinocchio::LOCAL).linear() -
      R.transpose() * gravity;
  pinocchio::computeJointJacobians(model, data);
  J.setZero();
  pinocchio::getFrameJacobian(model, data, frame, pinocchio::LOCAL, J);
}

}  // namespace elastic_hil::gateway
