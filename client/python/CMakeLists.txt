# The Python package's compiled part, built by scikit-build-core (pyproject.toml): srdh._native
# (src/native.cc and src/wire.cc, nanobind) on srdh_local, from the repository root with SRDH_PYTHON_ONLY (the
# engine, the core and Embree; no gRPC, no server), and the gRPC stubs srdh/v1/*_pb2*.py
# generated from ../../proto by grpc_tools.protoc. The repository must be reachable at ../..:
# pip builds a local directory in place, so `pip install ./client/python` from a checkout does.
cmake_minimum_required(VERSION 3.25)
project(srdh_python LANGUAGES CXX)

if(NOT CMAKE_CXX_COMPILER_LAUNCHER)
  find_program(SRDH_CCACHE ccache)
  if(SRDH_CCACHE)
    set(CMAKE_CXX_COMPILER_LAUNCHER "${SRDH_CCACHE}")
  endif()
endif()
set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
set(SRDH_PYTHON_ONLY ON CACHE BOOL "" FORCE)

set(SRDH_ROOT "${CMAKE_CURRENT_SOURCE_DIR}/../..")
if(DEFINED ENV{SRDH_ROOT})
  set(SRDH_ROOT "$ENV{SRDH_ROOT}")
endif()
if(NOT EXISTS "${SRDH_ROOT}/client/local_tracer.h" OR NOT EXISTS "${SRDH_ROOT}/proto/srdh/v1/srdh.proto")
  message(FATAL_ERROR "srdh: the repository is not at ${SRDH_ROOT} (build client/python from a checkout, in place, "
                      "or set SRDH_ROOT to one)")
endif()
add_subdirectory("${SRDH_ROOT}" srdh EXCLUDE_FROM_ALL)

find_package(Python 3.9 REQUIRED COMPONENTS Interpreter Development.Module)
find_package(nanobind CONFIG REQUIRED)
# NOMINSIZE: the packing loops of wire.cc run per ray, on every batch (nanobind would build for size).
nanobind_add_module(_native NB_STATIC NOMINSIZE src/native.cc src/wire.cc src/drjit_pool.cc)
target_link_libraries(_native PRIVATE srdh_local ${CMAKE_DL_LIBS})
install(TARGETS _native LIBRARY DESTINATION srdh)

# The stubs, as protoc writes them for srdh/v1/srdh.proto (package srdh.v1: srdh/v1/srdh_pb2.py
# and srdh/v1/srdh_pb2_grpc.py); srdh/v1/__init__.py is in the source tree.
set(stubs "${CMAKE_CURRENT_BINARY_DIR}/stubs")
set(stub_files "${stubs}/srdh/v1/srdh_pb2.py" "${stubs}/srdh/v1/srdh_pb2_grpc.py")
add_custom_command(
  OUTPUT ${stub_files}
  COMMAND ${CMAKE_COMMAND} -E make_directory "${stubs}"
  COMMAND "${Python_EXECUTABLE}" -m grpc_tools.protoc "-I${SRDH_ROOT}/proto" "--python_out=${stubs}"
          "--grpc_python_out=${stubs}" "${SRDH_ROOT}/proto/srdh/v1/srdh.proto"
  DEPENDS "${SRDH_ROOT}/proto/srdh/v1/srdh.proto"
  COMMENT "grpc_tools.protoc srdh/v1/srdh.proto")
add_custom_target(srdh_python_stubs ALL DEPENDS ${stub_files})
install(FILES ${stub_files} DESTINATION srdh/v1)
