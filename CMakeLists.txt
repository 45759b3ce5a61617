# The native cycle core: one small extension per side of the bus, sources next to the Python they
# mirror. Built by scikit-build-core as part of `pip install -e .` (.ci/setup).
#   gateway/native/        -> gateway._native        (observer (12), controllers, friction (4), the fused
#                             estimators, the cycle assembler: plain C++ headers, one bindings.cpp;
#                             -DELASTIC_HIL_CHECK_HEADERS=ON compiles each header alone)
#   virtual_robot/native/  -> virtual_robot._native  (the plant's kernels; added on its own branch)
#   drivers/native/        -> drivers._native        (bus I/O fast path on python-can's sockets; no Pinocchio)
# Neither side's kernels may call the other's: each directory builds its own module and links
# only Pinocchio.
cmake_minimum_required(VERSION 3.18...3.31)
project(elastic_hil_native LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "" FORCE)
endif()
# -O2, no -ffast-math and no -march=native: the kernels must agree with the Python engine (and
# with Pinocchio's own wheel, built for baseline x86-64) to rounding, not by luck
set(CMAKE_CXX_FLAGS_RELEASE "-O2 -DNDEBUG")

find_package(Python 3.11 REQUIRED COMPONENTS Interpreter Development.Module)

# nanobind and the cmeel prefix (Pinocchio, Eigen, Boost from the pin / cmeel-* wheels) live in
# the interpreter's site-packages: ask it, so a plain `cmake` run against the venv works too
execute_process(COMMAND "${Python_EXECUTABLE}" -m nanobind --cmake_dir
                OUTPUT_VARIABLE nanobind_ROOT OUTPUT_STRIP_TRAILING_WHITESPACE COMMAND_ERROR_IS_FATAL ANY)
execute_process(COMMAND "${Python_EXECUTABLE}" -c "import sysconfig; print(sysconfig.get_paths()['platlib'] + '/cmeel.prefix')"
                OUTPUT_VARIABLE CMEEL_PREFIX OUTPUT_STRIP_TRAILING_WHITESPACE COMMAND_ERROR_IS_FATAL ANY)
list(APPEND CMAKE_PREFIX_PATH "${CMEEL_PREFIX}")
find_package(nanobind CONFIG REQUIRED)
find_package(pinocchio CONFIG REQUIRED)
message(STATUS "elastic-hil native: Pinocchio ${pinocchio_VERSION} from ${CMEEL_PREFIX}")

# The extensions find libpinocchio_default.so in the cmeel prefix: next to them once installed
# into site-packages (gateway/ -> ../cmeel.prefix/lib), else at the prefix they were built against.
set(ELASTIC_HIL_NATIVE_RPATH "$ORIGIN/../cmeel.prefix/lib;${CMEEL_PREFIX}/lib")

add_subdirectory(gateway/native)
add_subdirectory(drivers/native)
# The plant's kernels (branch plant): virtual_robot/native/CMakeLists.txt builds virtual_robot._native,
# as gateway/native/CMakeLists.txt does for its side: a target of its own name (virtual_robot_native)
# with OUTPUT_NAME _native, INSTALL_RPATH ${ELASTIC_HIL_NATIVE_RPATH}, linked to
# pinocchio::pinocchio_default, installed to DESTINATION virtual_robot. .ci/setup rebuilds on any
# change of a */native/*.cpp|hpp|h or CMakeLists.txt.
if(EXISTS "${CMAKE_CURRENT_SOURCE_DIR}/virtual_robot/native/CMakeLists.txt")
  add_subdirectory(virtual_robot/native)
endif()
