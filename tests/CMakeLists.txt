# One ctest entry per test binary. The third-party scenes come from SRDH_SCENES in the
# environment ctest runs in, read when the tests run (not fixed here); without it the tests
# that need them skip, saying so.
# Reference rays with known answers, shared by the tests (tests/ref_fixture.h).
add_library(srdh_test_support STATIC ref_fixture.cc reference_tracer.cc)
target_include_directories(srdh_test_support PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(srdh_test_support PUBLIC srdh_core GTest::gtest)

# The tests' own code is compiled at -O1 (a third less compile time than -O3); what they
# exercise, the libraries and srdh_test_support, keeps the build's optimisation.
set(SRDH_TEST_COMPILE_OPTIONS -O1)

function(srdh_test name)
  add_executable(${name} ${ARGN})
  target_compile_options(${name} PRIVATE ${SRDH_TEST_COMPILE_OPTIONS})
  target_include_directories(${name} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
  target_link_libraries(${name} PRIVATE srdh_core srdh_test_support GTest::gtest_main GTest::gmock)
  add_dependencies(${name} bundled_scenes srdh-tool srdh-server srdh)
  add_test(NAME ${name} COMMAND ${name})
  set_tests_properties(${name} PROPERTIES
    ENVIRONMENT "SRDH_BUNDLED_SCENES=${SRDH_BUNDLED_SCENES};SRDH_TOOL=$<TARGET_FILE:srdh-tool>;SRDH_SERVER_BIN=$<TARGET_FILE:srdh-server>;SRDH_CLI=$<TARGET_FILE:srdh>;SRDH_TOOLS_DIR=${CMAKE_SOURCE_DIR}/.tools"
    TIMEOUT 600)
endfunction()

srdh_test(loaders_test core/scene/loaders_test.cc)
srdh_test(bvh_test core/bvh/bvh_test.cc)
srdh_test(intersect_test core/bvh/intersect_test.cc)
srdh_test(traverse_test core/bvh/traverse_test.cc)
srdh_test(wide_test core/bvh/wide_test.cc)
srdh_test(wide_collapse_test core/bvh/wide_collapse_test.cc)
srdh_test(precision_test core/bvh/precision_test.cc)
srdh_test(reference_test core/bvh/reference_test.cc)
srdh_test(ray_io_test core/rays/ray_io_test.cc)
srdh_test(sha256_test core/util/sha256_test.cc)
srdh_test(shadow_rays_test core/workload/shadow_rays_test.cc)
srdh_test(srdh_builder_test core/srdh/srdh_builder_test.cc)
srdh_test(refine_test core/srdh/refine_test.cc)
srdh_test(sah_subset_test core/srdh/sah_subset_test.cc)
srdh_test(occluders_test core/srdh/occluders_test.cc)
srdh_test(srdh_tool_test tools/srdh_tool_test.cc)
# The engine alone: no gRPC, no HTTP, no store linked in.
srdh_test(engine_test engine/engine_test.cc)
target_link_libraries(engine_test PRIVATE srdh_engine)
# The tree bundle WatchTree sends attached clients: round trips and refusals.
srdh_test(tree_bundle_test engine/tree_bundle_test.cc)
target_link_libraries(tree_bundle_test PRIVATE srdh_local)
# The store and the replicas' rebuild claim alone (tests/store/).
add_subdirectory(store)
# The gRPC and HTTP sides in process (no server): tables, conversion, the stats report and its formats.
add_subdirectory(rpc)
add_subdirectory(http)

srdh_test(server_test service/server_test.cc)
target_link_libraries(server_test PRIVATE srdh_client)
srdh_test(replicas_test service/replicas_test.cc)
target_link_libraries(replicas_test PRIVATE srdh_client)
srdh_test(shared_store_test service/shared_store_test.cc)
target_link_libraries(shared_store_test PRIVATE srdh_client)
srdh_test(tools_test service/tools_test.cc)
target_link_libraries(tools_test PRIVATE srdh_client)
# The Python client's raw_scene_id_of, for the ids the CLI's upload-mesh must match.
target_compile_definitions(tools_test PRIVATE SRDH_VENV_PYTHON="${CMAKE_SOURCE_DIR}/.venv/bin/python")
srdh_test(hostile_test service/hostile_test.cc)
target_link_libraries(hostile_test PRIVATE srdh_client ZLIB::ZLIB)
# Far triangles, geometry beyond the rays' range, tiny directions and a 1e-40 scene, on every
# configuration through a real server.
srdh_test(numeric_extremes_test service/numeric_extremes_test.cc)
target_link_libraries(numeric_extremes_test PRIVATE srdh_client)
srdh_test(concurrency_test service/concurrency_test.cc)
target_link_libraries(concurrency_test PRIVATE srdh_rpc)
srdh_test(auth_test service/auth_test.cc)
target_link_libraries(auth_test PRIVATE srdh_client)

# The Python client over TLS with tokens (grpcio from .venv: deploy/install-python.sh).
add_test(NAME python_client_test COMMAND ${CMAKE_SOURCE_DIR}/.venv/bin/python ${CMAKE_CURRENT_SOURCE_DIR}/service/python_client_test.py)
set_tests_properties(python_client_test PROPERTIES ENVIRONMENT "SRDH_SERVER_BIN=$<TARGET_FILE:srdh-server>" TIMEOUT 300)

if(SRDH_BENCHMARKS)
  add_subdirectory(bench)
endif()
add_subdirectory(mitsuba)

# srdh-render against a real server (tests/data holds its reference image).
srdh_test(render_test service/render_test.cc)
target_link_libraries(render_test PRIVATE PkgConfig::OIIO)
target_compile_definitions(render_test PRIVATE SRDH_TEST_DATA="${CMAKE_CURRENT_SOURCE_DIR}/data")
add_dependencies(render_test srdh-render)
set_property(TEST render_test APPEND PROPERTY ENVIRONMENT "SRDH_RENDER=$<TARGET_FILE:srdh-render>")

# The Python package (client/python, installed into .venv by deploy/install-python.sh) with
# pytest against a real server.
add_test(NAME python_package_test COMMAND ${CMAKE_SOURCE_DIR}/.venv/bin/python -m pytest -q ${CMAKE_SOURCE_DIR}/client/python/tests)
set_tests_properties(python_package_test PROPERTIES
  ENVIRONMENT "SRDH_SERVER_BIN=$<TARGET_FILE:srdh-server>;SRDH_BUNDLED_SCENES=${SRDH_BUNDLED_SCENES};SRDH_FIXTURES=${CMAKE_CURRENT_SOURCE_DIR}/fixtures" TIMEOUT 300)

# A project outside the tree that installs the client and links it (CMake and pkg-config).
add_test(NAME consumer_test COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/consumer/run.sh ${CMAKE_BINARY_DIR} $<TARGET_FILE:srdh-server> ${SRDH_BUNDLED_SCENES}/room)
set_tests_properties(consumer_test PROPERTIES TIMEOUT 300
  ENVIRONMENT "SRDH_CONSUMER_CXXFLAGS=${CMAKE_CXX_FLAGS};SRDH_CONSUMER_LDFLAGS=${CMAKE_EXE_LINKER_FLAGS}")

# The built-in dashboard in Debian's chromium, driven by playwright-core
# (deploy/install-browser-tests.sh); screenshots into the build's tests/browser/.
add_test(NAME dashboard_test COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/browser/dashboard_test.sh)
set_tests_properties(dashboard_test PROPERTIES
  ENVIRONMENT "SRDH_SERVER_BIN=$<TARGET_FILE:srdh-server>;SRDH_CLI=$<TARGET_FILE:srdh>;SRDH_TOOL=$<TARGET_FILE:srdh-tool>;SRDH_BUNDLED_SCENES=${SRDH_BUNDLED_SCENES};SRDH_SCREENSHOTS=${CMAKE_CURRENT_BINARY_DIR}/browser"
  TIMEOUT 300)

# A real Prometheus (Debian's package) scraping a real server, with deploy/prometheus's rules
# and deploy/grafana's dashboard queries.
add_test(NAME prometheus_test COMMAND ${CMAKE_SOURCE_DIR}/.venv/bin/python ${CMAKE_CURRENT_SOURCE_DIR}/prometheus/prometheus_test.py)
set_tests_properties(prometheus_test PROPERTIES
  ENVIRONMENT "SRDH_SERVER_BIN=$<TARGET_FILE:srdh-server>;SRDH_TOOL=$<TARGET_FILE:srdh-tool>;SRDH_BUNDLED_SCENES=${SRDH_BUNDLED_SCENES}"
  TIMEOUT 300)

# deploy/: the Kubernetes manifests rendered and validated offline, the Dockerfile's build steps.
# The source layout: no include loops between server/ folders, gRPC only in rpc/, no file
# over 700 lines (docs/design.md, "The system").
add_test(NAME layers_test COMMAND ${CMAKE_SOURCE_DIR}/.venv/bin/python ${CMAKE_CURRENT_SOURCE_DIR}/layout/layers_test.py)
add_test(NAME deploy_test COMMAND ${CMAKE_SOURCE_DIR}/.venv/bin/python ${CMAKE_CURRENT_SOURCE_DIR}/deploy/deploy_test.py)
set_tests_properties(deploy_test PROPERTIES TIMEOUT 120)

# The HTTP side against hostile clients: bodies, slow and idle connections, over HTTP and HTTPS.
srdh_test(http_test service/http_test.cc)
target_link_libraries(http_test PRIVATE OpenSSL::SSL ZLIB::ZLIB)

# Roles and sampling, per-client stream bounds and idle streams, tree file versions.
srdh_test(tree_file_test core/bvh/tree_file_test.cc)
srdh_test(roles_streams_test service/roles_streams_test.cc)
target_link_libraries(roles_streams_test PRIVATE srdh_client)

# Images decoded from memory only (format from the bytes), one interval convention on every
# tree, and a real server whose working directory holds a FIFO named like a texture.
srdh_test(images_test core/scene/images_test.cc)
target_link_libraries(images_test PRIVATE PkgConfig::OIIO)
srdh_test(boundary_test core/embree/boundary_test.cc)
srdh_test(images_server_test service/images_server_test.cc)
target_link_libraries(images_server_test PRIVATE srdh_client)

# Unix sockets and shared-memory batches from C++, the CLI and srdh-render, and regions that
# another user's process or another token tries to take over (shm_attacker, run as another
# uid; more hostile cases: client/python/tests/test_local_transports.py).
add_executable(shm_attacker service/shm_attacker.cc)
target_link_libraries(shm_attacker PRIVATE srdh_client)
srdh_test(local_transport_test service/local_transport_test.cc)
target_link_libraries(local_transport_test PRIVATE srdh_client)
add_dependencies(local_transport_test srdh-render shm_attacker)
set_property(TEST local_transport_test APPEND PROPERTY ENVIRONMENT "SRDH_RENDER=$<TARGET_FILE:srdh-render>;SRDH_SHM_ATTACKER=$<TARGET_FILE:shm_attacker>")

# The embedded library (client/local_tracer.h): the engine in the caller's process, no gRPC.
srdh_test(local_tracer_test client/local_tracer_test.cc)
target_link_libraries(local_tracer_test PRIVATE srdh_local)

# Attached mode (client/attached_tracer.h) against a real server: the same answers as the
# server's, version after version; its traffic in GetStats and /metrics; the server gone and back.
srdh_test(attached_test client/attached_test.cc)
target_link_libraries(attached_test PRIVATE srdh_attached)

# The longest entries first, also on a fresh clone where ctest has no timings of its own yet
# (seconds on two cores), so that `ctest -j` does not leave one of them running alone at the end.
foreach(entry server_test:60 hostile_test:45 shared_store_test:28 http_test:24 srdh_tool_test:18
              python_package_test:16 prometheus_test:15 dashboard_test:13 roles_streams_test:12)
  string(REPLACE ":" ";" entry ${entry})
  list(GET entry 0 name)
  list(GET entry 1 seconds)
  set_tests_properties(${name} PROPERTIES COST ${seconds})
endforeach()
