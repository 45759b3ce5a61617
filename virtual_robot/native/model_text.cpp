// The one translation unit with Boost.Serialization in it (the heaviest include of Pinocchio):
// the model arrives from Python as pin.Model.saveToString's text archive, exact to the last bit.
#include <pinocchio/serialization.hpp>
#include <stdexcept>

#include "plant_kernel.hpp"

namespace elastic_hil::plant {

pinocchio::Model model_from_text(const std::string& text) {
  pinocchio::Model m;
  m.loadFromString(text);
  if (m.nq != m.nv) throw std::invalid_argument("the model must have nq == nv (revolute joints)");
  return m;
}

}  // namespace elastic_hil::plant
