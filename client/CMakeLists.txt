add_library(srdh_client STATIC client.cc)
target_include_directories(srdh_client PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/..)
target_link_libraries(srdh_client PUBLIC srdh_proto srdh_util absl::status absl::statusor absl::strings nlohmann_json::nlohmann_json)

add_executable(srdh srdh_cli.cc)
target_link_libraries(srdh PRIVATE srdh_client CLI11::CLI11 nlohmann_json::nlohmann_json)

# The renderer: the scene read locally for shading, all visibility from the service.
add_executable(srdh-render srdh_render.cc)
target_link_libraries(srdh-render PRIVATE srdh_client srdh_core CLI11::CLI11 PkgConfig::OIIO)
