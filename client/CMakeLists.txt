# The engine in the renderer's own process (client/local_tracer.h): no gRPC, no server.
add_library(srdh_local STATIC local_tracer.cc)
target_include_directories(srdh_local PUBLIC $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/..>)
target_link_libraries(srdh_local PUBLIC srdh_engine absl::status absl::statusor absl::strings)
if(SRDH_PYTHON_ONLY)
  return()  # the Python extension links srdh_local only
endif()

add_library(srdh_client STATIC client.cc mesh.cc shm.cc)
target_include_directories(srdh_client PUBLIC $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/..> $<INSTALL_INTERFACE:include>)
target_link_libraries(srdh_client PUBLIC srdh_proto srdh_util absl::status absl::statusor absl::strings nlohmann_json::nlohmann_json)

add_executable(srdh srdh_cli.cc)
target_link_libraries(srdh PRIVATE srdh_client CLI11::CLI11 nlohmann_json::nlohmann_json)

# The renderer: the scene read locally for shading, all visibility from the service (or, with
# --local, from the engine in its own process).
add_executable(srdh-render srdh_render.cc)
target_link_libraries(srdh-render PRIVATE srdh_client srdh_local srdh_attached srdh_core CLI11::CLI11 PkgConfig::OIIO)

# The client as a library for renderers: `cmake --install build --prefix P`, then
# find_package(srdh CONFIG) and target_link_libraries(app srdh::srdh_client), or pkg-config
# srdh-client (tests/consumer builds one of each).
include(GNUInstallDirs)
include(CMakePackageConfigHelpers)
install(TARGETS srdh_client srdh_proto srdh_util EXPORT srdhTargets
        ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR} INCLUDES DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
install(FILES client.h mesh.h shm.h DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}/client)
install(TARGETS srdh srdh-render RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
install(EXPORT srdhTargets NAMESPACE srdh:: DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/srdh)
file(WRITE ${CMAKE_CURRENT_BINARY_DIR}/srdhConfig.cmake [=[
include(CMakeFindDependencyMacro)
find_dependency(Protobuf)
find_dependency(gRPC CONFIG)
find_dependency(absl CONFIG)
find_dependency(nlohmann_json)
find_dependency(OpenSSL)
include("${CMAKE_CURRENT_LIST_DIR}/srdhTargets.cmake")
]=])
write_basic_package_version_file(${CMAKE_CURRENT_BINARY_DIR}/srdhConfigVersion.cmake VERSION ${PROJECT_VERSION} COMPATIBILITY SameMajorVersion)
install(FILES ${CMAKE_CURRENT_BINARY_DIR}/srdhConfig.cmake ${CMAKE_CURRENT_BINARY_DIR}/srdhConfigVersion.cmake
        DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/srdh)
configure_file(${CMAKE_CURRENT_SOURCE_DIR}/srdh-client.pc.in ${CMAKE_CURRENT_BINARY_DIR}/srdh-client.pc @ONLY)
install(FILES ${CMAKE_CURRENT_BINARY_DIR}/srdh-client.pc DESTINATION ${CMAKE_INSTALL_LIBDIR}/pkgconfig)

# Attached mode (client/attached_tracer.h): the embedded engine on the server's trees, streamed
# by WatchTree. Links gRPC, so it is its own target: srdh_local stays gRPC-free.
add_library(srdh_attached STATIC attached_tracer.cc)
target_include_directories(srdh_attached PUBLIC $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/..>)
target_link_libraries(srdh_attached PUBLIC srdh_local srdh_client srdh_engine)
