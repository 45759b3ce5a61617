# virtual_robot._native: the plant's cycle (De Luca (1)/(2) by RK4, friction (4), saturation) and
# the deterministic sensor model (encoder, tau_J, specific force (9)) in one call per cycle.
# Robot side only: links Pinocchio, never the gateway's kernels. Pinocchio's algorithms come
# precompiled from libpinocchio_default.so (PINOCCHIO_ENABLE_TEMPLATE_INSTANTIATION); the model
# arrives as Pinocchio's own boost text archive, hence Boost.Serialization.
find_package(Boost REQUIRED COMPONENTS serialization)
nanobind_add_module(virtual_robot_native NB_STATIC plant_kernel.cpp model_text.cpp bindings.cpp)
set_target_properties(virtual_robot_native PROPERTIES OUTPUT_NAME _native
                      INSTALL_RPATH "${ELASTIC_HIL_NATIVE_RPATH}" BUILD_WITH_INSTALL_RPATH ON)
target_link_libraries(virtual_robot_native PRIVATE pinocchio::pinocchio_default Boost::serialization)
install(TARGETS virtual_robot_native LIBRARY DESTINATION virtual_robot)
# nanobind_add_module builds for size (-Os) unless told otherwise; for Eigen and Pinocchio code that
# means calls where there should be inlined loops, many times slower (tests/benchmarks/bench_plant.py). The hot
# translation unit gets -O2 back (the last -O wins; the bindings and the model loading stay small).
set_source_files_properties(plant_kernel.cpp PROPERTIES COMPILE_OPTIONS "-O2")
