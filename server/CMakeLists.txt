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
  core/simd/simd.cc
  core/simd/wide_kernels_sse.cc
  core/simd/wide_kernels_avx2.cc
  core/simd/wide_kernels_avx512.cc
  core/rays/ray_io.cc
  core/workload/view.cc
  core/workload/shadow_rays.cc
  core/embree/device.cc
  core/embree/embree_scene.cc
  core/trace.cc
  core/srdh/all_hits.cc
  core/srdh/srdh_builder.cc
  core/srdh/refine.cc
  core/srdh/rotate.cc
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

add_executable(srdh-tool tools/srdh_tool.cc tools/tool_commands.cc)
target_link_libraries(srdh-tool PRIVATE srdh_core CLI11::CLI11)

# The engine: snapshots of a scene's trees, the registry of tree kinds, the query path and its
# statistics. No gRPC, no HTTP, no store: the service builds on it, never the other way.
add_library(srdh_engine STATIC
  engine/query_engine.cc
  engine/snapshot.cc
  engine/stats.cc
)
target_include_directories(srdh_engine PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(srdh_engine PUBLIC srdh_core absl::status absl::statusor absl::strings)

# The store: content-addressed scenes on disk, uploads, ray sets and their replica parts, the
# catalog with lazy load and eviction. It publishes the engine's snapshots; no gRPC, no HTTP.
add_library(srdh_store STATIC
  store/scene_store.cc
  store/store_lease.cc
)
target_include_directories(srdh_store PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(srdh_store PUBLIC srdh_engine srdh_core absl::status absl::statusor absl::strings)

add_library(srdh_service STATIC
  service/auth.cc
  service/convert.cc
  service/dashboard_page.cc
  service/http_endpoint.cc
  service/http_server.cc
  service/metrics.cc
  service/rebuild.cc
  service/store_poller.cc
  service/srdh_service.cc
)
target_include_directories(srdh_service PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(srdh_service PUBLIC srdh_store srdh_engine srdh_core srdh_proto gRPC::grpc++ prometheus-cpp::core OpenSSL::SSL ZLIB::ZLIB)

add_executable(srdh-server srdh_server.cc)
target_link_libraries(srdh-server PRIVATE srdh_service gRPC::grpc++_reflection CLI11::CLI11)
