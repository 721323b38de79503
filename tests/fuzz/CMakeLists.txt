# libFuzzer targets (clang only; deploy/fuzz.sh configures build-fuzz with clang, ASan and
# UBSan, and -fsanitize=fuzzer-no-link on everything so that our code is instrumented).
function(srdh_fuzz name)
  add_executable(${name} ${name}.cc)
  target_include_directories(${name} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
  target_link_options(${name} PRIVATE -fsanitize=fuzzer)
  target_link_libraries(${name} PRIVATE ${ARGN})
  list(APPEND SRDH_FUZZ_TARGETS ${name})
  set(SRDH_FUZZ_TARGETS ${SRDH_FUZZ_TARGETS} PARENT_SCOPE)
endfunction()

srdh_fuzz(fuzz_gltf srdh_core)
srdh_fuzz(fuzz_glb srdh_core)
srdh_fuzz(fuzz_obj srdh_core)
srdh_fuzz(fuzz_rays srdh_core)
srdh_fuzz(fuzz_manifest srdh_store)
srdh_fuzz(fuzz_upload srdh_store srdh_proto)
srdh_fuzz(fuzz_rpc srdh_rpc)
add_custom_target(fuzz_all DEPENDS ${SRDH_FUZZ_TARGETS})
