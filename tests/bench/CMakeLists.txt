# Benchmarks: a separate target, not part of ctest. See tests/bench/RESULTS.md.
add_executable(srdh-bench-core bench_core.cc)
target_link_libraries(srdh-bench-core PRIVATE srdh_core CLI11::CLI11)
add_executable(srdh-experiment experiment.cc heldout.cc)
target_link_libraries(srdh-experiment PRIVATE srdh_core CLI11::CLI11)
add_executable(srdh-bench-service bench_service.cc)
target_link_libraries(srdh-bench-service PRIVATE srdh_core srdh_client srdh_service CLI11::CLI11)
add_executable(srdh-bench-wide bench_wide.cc)
target_link_libraries(srdh-bench-wide PRIVATE srdh_core CLI11::CLI11)
