# Benchmarks: a separate target, not part of ctest. See tests/bench/RESULTS.md.
add_executable(srdh-bench-core bench_core.cc)
target_link_libraries(srdh-bench-core PRIVATE srdh_core CLI11::CLI11)
add_executable(srdh-experiment experiment.cc)
target_link_libraries(srdh-experiment PRIVATE srdh_core CLI11::CLI11)
