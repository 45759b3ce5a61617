#include <nanobind/nanobind.h>
#include <nanobind/stl/string.h>
#include <pinocchio/multibody/model.hpp>
#include <pinocchio/multibody/data.hpp>
#include <pinocchio/serialization/model.hpp>
#include <pinocchio/algorithm/kinematics.hpp>
#include <pinocchio/algorithm/frames.hpp>
#include <pinocchio/algorithm/jacobian.hpp>
#include <pinocchio/algorithm/crba.hpp>
#include <pinocchio/algorithm/rnea.hpp>
namespace nb = nanobind;
NB_MODULE(_native, m) {
  m.def("nq_of", [](const std::string& s) { pinocchio::Model model; model.loadFromString(s); return model.nq; });
}
