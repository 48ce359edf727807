cmake_minimum_required(VERSION 3.18)
project(stlrob LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)

find_package(Python 3.9 REQUIRED COMPONENTS Interpreter Development.Module)
find_package(pybind11 CONFIG REQUIRED)

# Eigen: the cmeel-eigen build requirement ships headers and a CMake config; a
# system Eigen (e.g. Debian's libeigen3-dev) is the fallback.
execute_process(COMMAND "${Python_EXECUTABLE}" -m cmeel cmake
                OUTPUT_VARIABLE STLROB_CMEEL_PREFIX OUTPUT_STRIP_TRAILING_WHITESPACE
                ERROR_QUIET RESULT_VARIABLE _cmeel_rc)
if(_cmeel_rc EQUAL 0 AND STLROB_CMEEL_PREFIX)
  list(APPEND CMAKE_PREFIX_PATH "${STLROB_CMEEL_PREFIX}")
endif()
find_package(Eigen3 3.3 CONFIG REQUIRED NO_MODULE)

option(STLROB_SANITIZE "Build with AddressSanitizer and UBSan" OFF)

pybind11_add_module(_core MODULE
  cpp/bindings/module.cpp
  cpp/bindings/register_monitor.cpp
  cpp/stlrob/grad.cpp
  cpp/stlrob/offline.cpp
  cpp/stlrob/online.cpp
  cpp/stlrob/prefix.cpp
  cpp/stlrob/smooth.cpp)
target_include_directories(_core PRIVATE cpp)
target_link_libraries(_core PRIVATE Eigen3::Eigen)
target_compile_definitions(_core PRIVATE EIGEN_MPL2_ONLY)
if(STLROB_SANITIZE)
  target_compile_options(_core PRIVATE -fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=undefined)
  target_link_options(_core PRIVATE -fsanitize=address,undefined)
elseif(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
  target_compile_options(_core PRIVATE -O3)
endif()
# No contraction of a * b + c into an FMA (GCC contracts by default where the target has
# FMA: aarch64, -march=native, ...): results stay the same bit for bit on every CPU, and
# the AVX2 copy of cpp/stlrob/simd.hpp computes what the baseline copy computes.
if(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
  target_compile_options(_core PRIVATE -ffp-contract=off)
endif()

# The Python files and the grammar (python/stlrob/stl.lark) go into the wheel as the package.
install(TARGETS _core DESTINATION stlrob)
