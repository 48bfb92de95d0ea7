cmake_minimum_required(VERSION 3.16)
project(fivebar_runtime VERSION 0.1.0 LANGUAGES C)

# The C99 runtime of fivebar-jax: controller library, gain-file loader, fivebar-rt loop.
#   cmake -S export/runtime -B build && cmake --build build && ctest --test-dir build
# Options:
#   FIVEBAR_SANITIZE  build everything with AddressSanitizer + UndefinedBehaviorSanitizer
#   FIVEBAR_FUZZ      also build the libFuzzer target fuzz_loader (needs clang)
#   FIVEBAR_WERROR    warnings are errors (default ON)
option(FIVEBAR_SANITIZE "AddressSanitizer + UndefinedBehaviorSanitizer" OFF)
option(FIVEBAR_FUZZ "libFuzzer target for the gain-file loader (clang)" OFF)
option(FIVEBAR_WERROR "-Werror" ON)

set(CMAKE_C_STANDARD 99)
set(CMAKE_C_STANDARD_REQUIRED ON)
set(CMAKE_C_EXTENSIONS OFF)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

# -ffp-contract=off: no fused multiply-add, the same rounding on every machine.
set(FIVEBAR_WARNINGS -Wall -Wextra -Wpedantic -Wshadow -Wstrict-prototypes)
if(FIVEBAR_WERROR)
  list(APPEND FIVEBAR_WARNINGS -Werror)
endif()
add_compile_options(${FIVEBAR_WARNINGS} -ffp-contract=off)

if(FIVEBAR_SANITIZE)
  add_compile_options(-fsanitize=address,undefined -fno-sanitize-recover=all
                      -fno-omit-frame-pointer -g)
  add_link_options(-fsanitize=address,undefined)
endif()

# ---- the controller library: no allocation and no I/O outside the loader ----
add_library(fivebar STATIC
  src/kinematics.c src/dynamics.c src/control.c src/plant.c src/trajectory.c
  src/gainfile.c src/sha256.c src/generated_schema.c src/csv.c)
target_include_directories(fivebar PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(fivebar PUBLIC m)

# ---- the loop and the hardware back ends (POSIX) ----
add_library(fivebar_rtloop STATIC src/rt_loop.c src/hw_sim.c src/hw_epos2_stub.c)
target_link_libraries(fivebar_rtloop PUBLIC fivebar)

add_executable(fivebar-rt src/fivebar_rt.c)
target_link_libraries(fivebar-rt PRIVATE fivebar_rtloop)

add_executable(bench_tick bench/bench_tick.c)
target_link_libraries(bench_tick PRIVATE fivebar_rtloop)

# ---- fuzzing the loader ----
# fuzz_loader_random: a self-contained random-mutation driver (any compiler), run by ctest.
add_executable(fuzz_loader_random fuzz/fuzz_loader.c fuzz/random_driver.c)
target_link_libraries(fuzz_loader_random PRIVATE fivebar)
if(FIVEBAR_FUZZ)
  if(NOT CMAKE_C_COMPILER_ID MATCHES "Clang")
    message(FATAL_ERROR "FIVEBAR_FUZZ needs clang (cmake -DCMAKE_C_COMPILER=clang)")
  endif()
  foreach(target fuzz_loader fuzz_eval_csv)
    add_executable(${target} fuzz/${target}.c)
    target_compile_options(${target} PRIVATE -fsanitize=fuzzer,address,undefined -g)
    target_link_options(${target} PRIVATE -fsanitize=fuzzer,address,undefined)
    target_link_libraries(${target} PRIVATE fivebar)
    target_compile_definitions(${target} PRIVATE
      FB_FUZZ_GAINS="${CMAKE_CURRENT_SOURCE_DIR}/tests/data/valid_gains.toml")
  endforeach()
endif()
# replay: the eval-CSV target over its seeds (a regression check of the entry point, no
# mutation: the fuzzing itself needs FIVEBAR_FUZZ)
add_executable(fuzz_eval_csv_replay fuzz/fuzz_eval_csv.c fuzz/replay_driver.c)
target_link_libraries(fuzz_eval_csv_replay PRIVATE fivebar)
target_compile_definitions(fuzz_eval_csv_replay PRIVATE
  FB_FUZZ_GAINS="${CMAKE_CURRENT_SOURCE_DIR}/tests/data/valid_gains.toml")

# ---- tests ----
enable_testing()
set(TDATA ${CMAKE_CURRENT_SOURCE_DIR}/tests/data)
set(CORPUS ${CMAKE_CURRENT_SOURCE_DIR}/tests/corpus)
foreach(t sha256 kinematics dynamics control loader)
  add_executable(test_${t} tests/test_${t}.c)
  target_link_libraries(test_${t} PRIVATE fivebar_rtloop)
  add_test(NAME ${t} COMMAND test_${t} ${TDATA}/valid_gains.toml ${CORPUS} ${TDATA}/valid_plant.toml)
endforeach()

add_test(NAME rt_run_fast
  COMMAND fivebar-rt run --gains ${TDATA}/valid_gains.toml --fast --duration 2
          --log ${CMAKE_CURRENT_BINARY_DIR}/rt_run_fast.csv)
add_test(NAME rt_run_realtime
  COMMAND fivebar-rt run --gains ${TDATA}/valid_gains.toml --duration 0.5 --no-rt
          --stats ${CMAKE_CURRENT_BINARY_DIR}/rt_run_realtime.json)
add_test(NAME rt_safe_state_on_lost_encoder
  COMMAND fivebar-rt run --gains ${TDATA}/valid_gains.toml --fast --duration 1
          --lose-encoder-at 100)
set_tests_properties(rt_safe_state_on_lost_encoder PROPERTIES WILL_FAIL TRUE)
# each monitor latches its named fault on its injected fault (exit 1, the fault on stderr)
foreach(case "block-at;1500;stuck_encoder" "freeze-encoder-at;1500;stuck_encoder"
        "reference-jump-at;1500:0.3;reference" "payload;2.0;saturation_time"
        "miss-deadlines-at;1500:5;overrun" "fail-torque-write-at;1500;torque_write")
  list(GET case 0 option)
  list(GET case 1 value)
  list(GET case 2 fault)
  add_test(NAME rt_fault_${fault}_on_${option}
    COMMAND fivebar-rt run --gains ${TDATA}/valid_gains.toml --fast --duration 3
            --${option} ${value})
  set_tests_properties(rt_fault_${fault}_on_${option} PROPERTIES
    PASS_REGULAR_EXPRESSION "fault at tick [0-9]+: ${fault}")
endforeach()
add_test(NAME rt_refuses_unreachable_circle
  COMMAND fivebar-rt run --gains ${TDATA}/valid_gains.toml --fast --circle-center 0.0775,0.60)
set_tests_properties(rt_refuses_unreachable_circle PROPERTIES WILL_FAIL TRUE)
add_test(NAME rt_epos2_stub_refuses
  COMMAND fivebar-rt run --gains ${TDATA}/valid_gains.toml --backend epos2 --duration 1)
set_tests_properties(rt_epos2_stub_refuses PROPERTIES WILL_FAIL TRUE)
add_test(NAME rt_check_plant COMMAND fivebar-rt check --plant ${TDATA}/valid_plant.toml)
add_test(NAME rt_check_robot
  COMMAND fivebar-rt check --gains ${TDATA}/valid_gains.toml --robot ${TDATA}/valid_robot.toml)
add_test(NAME fuzz_loader_random_smoke
  COMMAND fuzz_loader_random -seconds=2 ${CORPUS})
add_test(NAME fuzz_eval_csv_replay_seeds
  COMMAND fuzz_eval_csv_replay ${CMAKE_CURRENT_SOURCE_DIR}/fuzz/seeds_eval)

install(TARGETS fivebar-rt RUNTIME DESTINATION bin)
install(TARGETS fivebar fivebar_rtloop ARCHIVE DESTINATION lib)
install(DIRECTORY include/ DESTINATION include)
