cmake_minimum_required(VERSION 3.16)
project(mujoco_c_peer LANGUAGES C)

# The MuJoCo C peer of benchmarks/bench_rollout.py: MuJoCo's C engine (the libmujoco and headers
# that the `mujoco` pip wheel ships) closed by the runtime's controller (export/runtime, linked
# as is).
#   cmake -S benchmarks/mujoco_c_peer -B build/peer && cmake --build build/peer
# MUJOCO_DIR: the wheel's package folder (default: asked from Python3's `import mujoco`).
set(CMAKE_C_STANDARD 99)
set(CMAKE_C_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

set(MUJOCO_DIR "" CACHE PATH "folder of the mujoco Python package (include/, libmujoco.so.*)")
if(NOT MUJOCO_DIR)
  find_package(Python3 REQUIRED COMPONENTS Interpreter)
  execute_process(
    COMMAND ${Python3_EXECUTABLE} -c "import mujoco, os; print(os.path.dirname(mujoco.__file__))"
    OUTPUT_VARIABLE MUJOCO_DIR OUTPUT_STRIP_TRAILING_WHITESPACE RESULT_VARIABLE found)
  if(NOT found EQUAL 0)
    message(FATAL_ERROR "mujoco_c_peer: cannot import mujoco; pass -DMUJOCO_DIR=...")
  endif()
endif()
file(GLOB MUJOCO_LIBRARY "${MUJOCO_DIR}/libmujoco.so*")
if(NOT MUJOCO_LIBRARY OR NOT EXISTS "${MUJOCO_DIR}/include/mujoco/mujoco.h")
  message(FATAL_ERROR "mujoco_c_peer: no libmujoco.so* and include/mujoco/mujoco.h in ${MUJOCO_DIR}")
endif()
list(GET MUJOCO_LIBRARY 0 MUJOCO_LIBRARY)
add_library(mujoco SHARED IMPORTED)
set_target_properties(mujoco PROPERTIES IMPORTED_LOCATION "${MUJOCO_LIBRARY}"
                      INTERFACE_INCLUDE_DIRECTORIES "${MUJOCO_DIR}/include")

# the runtime's controller library (target `fivebar`), built from its own CMakeLists
set(FIVEBAR_RUNTIME_DIR "${CMAKE_CURRENT_SOURCE_DIR}/../../export/runtime" CACHE PATH
    "export/runtime of fivebar-jax")
add_subdirectory(${FIVEBAR_RUNTIME_DIR} fivebar_runtime EXCLUDE_FROM_ALL)

find_package(Threads REQUIRED)
add_executable(mujoco_c_peer mujoco_c_peer.c)
target_compile_options(mujoco_c_peer PRIVATE -Wall -Wextra -O2)
target_link_libraries(mujoco_c_peer PRIVATE fivebar mujoco Threads::Threads m)
get_filename_component(MUJOCO_LIBDIR "${MUJOCO_LIBRARY}" DIRECTORY)
set_target_properties(mujoco_c_peer PROPERTIES BUILD_RPATH "${MUJOCO_LIBDIR}")
