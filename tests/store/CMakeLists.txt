# The store and the replicas' rebuild claim in process: no server, no gRPC, nothing above
# srdh_replica linked. store_test: the manifest parser, StoreLayout's paths, the memory
# budget's eviction and lazy reload, what the ray set counts toward a rebuild (srdh_store alone); rebuild_claim_test: the claim and its
# lease across claimants and processes (srdh_replica).
function(srdh_store_test name lib)
  add_executable(${name} ${ARGN})
  target_compile_options(${name} PRIVATE ${SRDH_TEST_COMPILE_OPTIONS})
  target_include_directories(${name} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/..)
  target_link_libraries(${name} PRIVATE ${lib} GTest::gtest_main GTest::gmock)
  add_test(NAME ${name} COMMAND ${name})
  set_tests_properties(${name} PROPERTIES TIMEOUT 300)
endfunction()

srdh_store_test(store_test srdh_store manifest_test.cc layout_test.cc eviction_test.cc ray_reservoir_test.cc)
srdh_store_test(rebuild_claim_test srdh_replica rebuild_claim_test.cc)
