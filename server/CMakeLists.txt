# Content ids (SHA-256 and the canonical manifest): shared with the client library, which
# computes a scene's id without uploading it.
add_library(srdh_util STATIC core/util/sha256.cc core/util/scene_id.cc)
target_include_directories(srdh_util PUBLIC $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}> $<INSTALL_INTERFACE:include>)
target_link_libraries(srdh_util PUBLIC OpenSSL::Crypto)

add_library(srdh_core STATIC
  core/scene/scene.cc
  core/scene/frame.cc
  core/scene/alpha_texture.cc
  core/scene/load_gltf.cc
  core/scene/load_obj.cc
  core/scene/load_scene.cc
  core/scene/file_source.cc
  core/bvh/bvh.cc
  core/bvh/tree_file.cc
  core/bvh/flatten.cc
  core/bvh/sah_builder.cc
  core/bvh/traverse.cc
  core/bvh/oracle.cc
  core/bvh/wide_build.cc
  core/bvh/wide_validate.cc
  core/simd/simd.cc
  core/simd/wide_kernels_sse.cc
  core/simd/wide_kernels_avx2.cc
  core/simd/wide_kernels_avx512.cc
  core/rays/ray_io.cc
  core/workload/view.cc
  core/workload/shadow_rays.cc
  core/device/embree_device.cc
  core/embree/embree_scene.cc
  core/trace/trace.cc
  core/srdh/all_hits.cc
  core/srdh/srdh_builder.cc
  core/srdh/occluders.cc
  core/srdh/refine.cc
  core/srdh/rotate.cc
  core/srdh/sah_subset.cc
  core/bvh/watertight.cc
)
target_include_directories(srdh_core PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
# One binary for any x86-64 CPU: the library is built for the baseline, and only the wide
# kernels' own translation units get wider instruction sets; core/simd/simd.cc picks one
# at run time from the CPU's features.
set_source_files_properties(core/simd/wide_kernels_avx2.cc PROPERTIES COMPILE_OPTIONS "-mavx2;-mfma;-mbmi;-mbmi2;-mlzcnt;-mpopcnt;-mf16c")
set_source_files_properties(core/simd/wide_kernels_avx512.cc PROPERTIES COMPILE_OPTIONS "-mavx512f;-mavx512vl;-mavx512dq;-mavx512bw;-mavx2;-mfma;-mbmi;-mbmi2;-mlzcnt;-mpopcnt;-mf16c")
target_link_libraries(srdh_core
  PUBLIC srdh_util embree TBB::tbb absl::status absl::statusor absl::strings nlohmann_json::nlohmann_json
  PRIVATE TinyGLTF::TinyGLTF tinyobjloader::tinyobjloader PkgConfig::OIIO)

if(NOT SRDH_PYTHON_ONLY)
  add_executable(srdh-tool tools/srdh_tool.cc tools/tool_commands.cc)
  target_link_libraries(srdh-tool PRIVATE srdh_core CLI11::CLI11)
endif()

# The engine: snapshots of a scene's trees, the registry of tree kinds, the query path and its
# statistics. No gRPC, no HTTP, no store: the service builds on it, never the other way.
add_library(srdh_engine STATIC
  engine/query_engine.cc
  engine/blocks.cc
  engine/snapshot.cc
  engine/stats.cc
  engine/stats_report.cc
  engine/intersect.cc
  engine/traffic.cc
  engine/drift.cc
  engine/learning.cc
  engine/next_snapshot.cc
  engine/tree_bundle.cc
  engine/tokens.cc
)
target_include_directories(srdh_engine PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(srdh_engine PUBLIC srdh_core absl::status absl::statusor absl::strings)
if(SRDH_PYTHON_ONLY)
  return()  # the Python extension's libraries end here (srdh_local: client/CMakeLists.txt)
endif()

# The store: content-addressed scenes on disk, uploads, ray sets and their replica parts, the
# catalog with lazy load and eviction. It publishes the engine's snapshots; no gRPC, no HTTP.
add_library(srdh_store STATIC
  store/content_hash.cc
  store/file_lock.cc
  store/layout.cc
  store/load_budget.cc
  store/manifest.cc
  store/posix_file.cc
  store/ray_reservoir.cc
  store/scene_commit.cc
  store/scene_entry.cc
  store/scene_files.cc
  store/scene_load.cc
  store/scene_catalog.cc
  store/scene_store.cc
  store/store_poll.cc
  store/upload.cc
)
target_include_directories(srdh_store PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(srdh_store PUBLIC srdh_engine srdh_core absl::status absl::statusor absl::strings)

# Replicas over one data directory: a scene's rebuild lease and the rebuild claim (request,
# claim, check the stored version, store, finish). On the store; no gRPC, no HTTP.
add_library(srdh_replica STATIC
  replica/rebuild_claim.cc
  replica/store_lease.cc
)
target_include_directories(srdh_replica PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(srdh_replica PUBLIC srdh_store srdh_engine srdh_core)

# Background SRDH rebuilds and the store poller, on the replicas' claim. No gRPC, no HTTP.
add_library(srdh_rebuild STATIC
  rebuild/rebuild.cc
  rebuild/rebuild_stats.cc
  rebuild/store_poller.cc
)
target_include_directories(srdh_rebuild PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(srdh_rebuild PUBLIC srdh_replica srdh_store srdh_engine srdh_core)

# The gRPC side: the srdh.v1 handlers, proto conversion (rpc/convert.cc), the method-to-role
# table and the stream bounds. gRPC and the proto live here and in nothing below.
add_library(srdh_rpc STATIC
  rpc/attached_clients.cc
  rpc/auth.cc
  rpc/convert.cc
  rpc/region_calls.cc
  rpc/regions.cc
  rpc/request_origin.cc
  rpc/doorbell.cc
  rpc/fd_handoff.cc
  rpc/srdh_service.cc
  rpc/stream_table.cc
  rpc/unix_socket.cc
)
target_include_directories(srdh_rpc PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(srdh_rpc PUBLIC srdh_rebuild srdh_store srdh_engine srdh_core srdh_proto gRPC::grpc++)

# The HTTP side: the epoll server, the dashboard, /api/stats and /metrics, formatted from the
# engine's statistics report. No gRPC, no proto, nothing of rpc/.
add_library(srdh_http STATIC
  http/dashboard_page.cc
  http/http_connection.cc
  http/http_endpoint.cc
  http/http_server.cc
  http/http_wire.cc
  http/metrics.cc
  http/stats_json.cc
)
target_include_directories(srdh_http PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(srdh_http PUBLIC srdh_engine srdh_core prometheus-cpp::core OpenSSL::SSL ZLIB::ZLIB)

add_executable(srdh-server srdh_server.cc)
target_link_libraries(srdh-server PRIVATE srdh_rpc srdh_http gRPC::grpc++_reflection CLI11::CLI11)
