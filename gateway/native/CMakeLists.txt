# gateway._native: the gateway's cycle (observer (12) + controller) in one call per cycle.
# One translation unit includes Pinocchio (its algorithms come precompiled from
# libpinocchio_default.so through PINOCCHIO_ENABLE_TEMPLATE_INSTANTIATION).
nanobind_add_module(gateway_native NB_STATIC cycle.cpp)
set_target_properties(gateway_native PROPERTIES OUTPUT_NAME _native
                      INSTALL_RPATH "${ELASTIC_HIL_NATIVE_RPATH}" BUILD_WITH_INSTALL_RPATH ON)
target_link_libraries(gateway_native PRIVATE pinocchio::pinocchio_default)
install(TARGETS gateway_native LIBRARY DESTINATION gateway)
