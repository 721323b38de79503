# Benchmarks: separate targets, not part of ctest. See tests/bench/RESULTS.md. What measures
# the service is built by default; experiments that ship nothing only with
# -DSRDH_EXPERIMENTS=ON (docs/benchmarks.md).
add_executable(srdh-bench-core bench_core.cc)
target_link_libraries(srdh-bench-core PRIVATE srdh_core CLI11::CLI11)
add_executable(srdh-experiment experiment.cc heldout.cc build_time.cc occluders.cc)
target_link_libraries(srdh-experiment PRIVATE srdh_core CLI11::CLI11)
# --sparse-rays' direction-aware binary orders (octant_orders.cc, a fork of the refiner the
# service does not run) are an experiment: measured only with SRDH_EXPERIMENTS.
target_compile_definitions(srdh-experiment PRIVATE SRDH_EXPERIMENTS=$<BOOL:${SRDH_EXPERIMENTS}>)
if(SRDH_EXPERIMENTS)
  target_sources(srdh-experiment PRIVATE octant_orders.cc)
endif()
add_executable(srdh-bench-service bench_service.cc)
target_link_libraries(srdh-bench-service PRIVATE srdh_core srdh_client srdh_engine CLI11::CLI11)
# The server fixture (tests/fixtures/server_process.h) reports through GoogleTest.
target_include_directories(srdh-bench-service PRIVATE ${CMAKE_SOURCE_DIR}/tests)
target_link_libraries(srdh-bench-service PRIVATE GTest::gtest)
add_executable(srdh-bench-local-transports bench_local_transports.cc)
target_include_directories(srdh-bench-local-transports PRIVATE ${CMAKE_SOURCE_DIR} ${CMAKE_SOURCE_DIR}/tests)
target_link_libraries(srdh-bench-local-transports PRIVATE srdh_core srdh_client CLI11::CLI11 GTest::gtest)
add_executable(srdh-bench-replicas bench_replicas.cc)
target_include_directories(srdh-bench-replicas PRIVATE ${CMAKE_SOURCE_DIR} ${CMAKE_SOURCE_DIR}/tests)
target_link_libraries(srdh-bench-replicas PRIVATE srdh_core srdh_client CLI11::CLI11 GTest::gtest)
add_executable(srdh-bench-wide bench_wide.cc)
target_link_libraries(srdh-bench-wide PRIVATE srdh_core CLI11::CLI11)
add_executable(srdh-bench-trades bench_trades.cc)
target_link_libraries(srdh-bench-trades PRIVATE srdh_core srdh_engine CLI11::CLI11)
if(SRDH_EXPERIMENTS)
  # Quantized child boxes, an experiment (the service ships float boxes): the kernel is built
  # with the AVX2 path's flags and run only where the CPU has AVX2.
  add_executable(srdh-bench-quantized bench_quantized.cc quantized.cc quantized_avx2.cc)
  set_source_files_properties(quantized_avx2.cc PROPERTIES COMPILE_OPTIONS "-mavx2;-mfma;-mbmi;-mbmi2;-mlzcnt;-mpopcnt;-mf16c")
  target_include_directories(srdh-bench-quantized PRIVATE ${CMAKE_SOURCE_DIR}/server)
  target_link_libraries(srdh-bench-quantized PRIVATE srdh_core CLI11::CLI11)
endif()
add_executable(srdh-bench-precision bench_precision.cc)
target_include_directories(srdh-bench-precision PRIVATE ${CMAKE_SOURCE_DIR}/tests)
target_link_libraries(srdh-bench-precision PRIVATE srdh_core CLI11::CLI11)
add_executable(srdh-bench-store bench_store.cc)
target_link_libraries(srdh-bench-store PRIVATE srdh_core CLI11::CLI11)
# The embedded library against Embree in the same process (client/local_tracer.h).
add_executable(srdh-bench-local bench_local.cc)
target_link_libraries(srdh-bench-local PRIVATE srdh_local CLI11::CLI11)
