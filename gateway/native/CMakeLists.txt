# gateway._native: the gateway's cycle (observer (12) or the fused estimators + controller + friction
# compensation (4)) in one call per cycle, and its per-frame cycle assembler. The algorithms are plain
# C++ headers without Python, each mirroring the Python module it is tested against (named at its top);
# bindings.cpp, the one translation unit, holds every nanobind binding and includes Pinocchio (its
# algorithms come precompiled from libpinocchio_default.so through PINOCCHIO_ENABLE_TEMPLATE_INSTANTIATION).
# NOMINSIZE: nanobind builds for size (-Os) by default; Eigen and Pinocchio code wants the -O2 of the
# top-level CMakeLists.
set(GATEWAY_NATIVE_HEADERS
    types.hpp least_squares.hpp accelerometer.hpp observer.hpp friction.hpp controllers.hpp dense_avx2.hpp
    row_product.hpp fused.hpp stiffness.hpp cycle.hpp assembler.hpp)
nanobind_add_module(gateway_native NB_STATIC NOMINSIZE bindings.cpp ${GATEWAY_NATIVE_HEADERS})
set_target_properties(gateway_native PROPERTIES OUTPUT_NAME _native
                      INSTALL_RPATH "${ELASTIC_HIL_NATIVE_RPATH}" BUILD_WITH_INSTALL_RPATH ON)
target_link_libraries(gateway_native PRIVATE pinocchio::pinocchio_default)
install(TARGETS gateway_native LIBRARY DESTINATION gateway)

# -DELASTIC_HIL_CHECK_HEADERS=ON: every header above compiled alone (a .cpp whose only line is
# `#include "x.hpp"`), with the module's compiler flags and Pinocchio's include paths and definitions but
# neither nanobind's nor Python's: a header that leans on another include or on Python fails to build.
# Configuring also refuses a header that includes nanobind or Python.h. Off by default (each header
# compiles the Pinocchio it includes: minutes, and nothing is installed).
option(ELASTIC_HIL_CHECK_HEADERS "compile each gateway/native header alone, without nanobind and Python" OFF)
if(ELASTIC_HIL_CHECK_HEADERS)
  set(_gateway_header_checks)
  foreach(_header IN LISTS GATEWAY_NATIVE_HEADERS)
    file(STRINGS "${CMAKE_CURRENT_SOURCE_DIR}/${_header}" _python_includes
         REGEX "^[ \t]*#[ \t]*include[ \t]*[<\"](nanobind/|Python\\.h)")
    if(_python_includes)
      message(FATAL_ERROR "gateway/native/${_header} includes Python (${_python_includes}): only bindings.cpp may")
    endif()
    get_filename_component(_stem "${_header}" NAME_WE)
    set(_check "${CMAKE_CURRENT_BINARY_DIR}/header_check/${_stem}.cpp")
    file(CONFIGURE OUTPUT "${_check}" CONTENT "#include \"${_header}\"\n" @ONLY)
    list(APPEND _gateway_header_checks "${_check}")
  endforeach()
  add_library(gateway_native_header_check OBJECT ${_gateway_header_checks})
  target_include_directories(gateway_native_header_check PRIVATE "${CMAKE_CURRENT_SOURCE_DIR}")
  target_link_libraries(gateway_native_header_check PRIVATE pinocchio::pinocchio_default)
  message(STATUS "elastic-hil native: gateway/native's headers are compiled alone (gateway_native_header_check)")
endif()
