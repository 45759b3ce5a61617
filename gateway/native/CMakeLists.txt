# gateway._native: the gateway's cycle (observer (12) + controller) in one call per cycle.
# One translation unit includes Pinocchio (its algorithms come precompiled from
# libpinocchio_default.so through PINOCCHIO_ENABLE_TEMPLATE_INSTANTIATION).
# NOMINSIZE: nanobind builds for size (-Os) by default; Eigen and Pinocchio code wants the -O2 of the
# top-level CMakeLists (the plant's kernel measured 202 us a step at -Os against 8 us at -O2)
nanobind_add_module(gateway_native NB_STATIC NOMINSIZE cycle.cpp assembler.cpp)
set_target_properties(gateway_native PROPERTIES OUTPUT_NAME _native
                      INSTALL_RPATH "${ELASTIC_HIL_NATIVE_RPATH}" BUILD_WITH_INSTALL_RPATH ON)
target_link_libraries(gateway_native PRIVATE pinocchio::pinocchio_default)
install(TARGETS gateway_native LIBRARY DESTINATION gateway)
