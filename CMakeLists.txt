cmake_minimum_required(VERSION 3.25)
project(srdh VERSION 0.1.0 LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()


# SRDH_PYTHON_ONLY: only the libraries the Python package's native extension links (srdh_local
# and what it stands on: the engine, the core, Embree), for client/python/CMakeLists.txt, which
# adds this directory with it ON. No gRPC, no protobuf, no server, no tests or benchmarks.
option(SRDH_PYTHON_ONLY "build only srdh_local and the libraries below it (the Python extension's)" OFF)

find_package(embree 3 REQUIRED)
find_package(TBB REQUIRED)
find_package(TinyGLTF CONFIG REQUIRED)
find_package(tinyobjloader CONFIG REQUIRED)
find_package(nlohmann_json REQUIRED)
find_package(absl CONFIG REQUIRED)
if(NOT SRDH_PYTHON_ONLY)
  find_package(CLI11 CONFIG REQUIRED)
  find_package(GTest CONFIG REQUIRED)
  find_package(Protobuf REQUIRED)
  find_package(gRPC CONFIG REQUIRED)
  find_package(prometheus-cpp CONFIG REQUIRED)
endif()

# OpenImageIO's CMake config needs openimageio-tools and exports /usr/include/opencv4, which exists
# only with libopencv-dev. pkg-config gives the same library without that.
find_package(ZLIB REQUIRED)
find_package(OpenSSL REQUIRED)  # libcrypto: SHA-256 (core/util/sha256.h); libssl: the HTTP side's TLS
find_package(PkgConfig REQUIRED)
pkg_check_modules(OIIO REQUIRED IMPORTED_TARGET OpenImageIO)
# The HTTP side (/metrics, /api/stats, the dashboard; HTTPS with the server's certificate).

add_compile_options(-Wall -Wextra -Wno-unused-parameter -Wno-missing-field-initializers)
# The same arithmetic everywhere: no multiply-add is contracted into an FMA in one place and
# not in another, so the tests run the bits that ship and every SIMD path agrees with the
# scalar traversal (server/core/simd/wide_kernels_impl.h).
add_compile_options(-ffp-contract=off)

if(SRDH_PYTHON_ONLY)
  add_subdirectory(server)
  add_subdirectory(client)
  return()
endif()

add_subdirectory(proto)
add_subdirectory(server)
add_subdirectory(client)
add_subdirectory(scenes)

option(SRDH_FUZZ "build the libFuzzer targets of tests/fuzz (clang; see deploy/fuzz.sh)" OFF)
option(SRDH_BENCHMARKS "build the benchmarks of tests/bench (deploy/test.sh's quick tier builds without them)" ON)
option(SRDH_EXPERIMENTS "build the benchmarks of experiments that ship nothing (tests/bench; see docs/benchmarks.md)" OFF)
if(SRDH_FUZZ)
  add_subdirectory(tests/fuzz)
else()
  enable_testing()
  add_subdirectory(tests)
endif()
