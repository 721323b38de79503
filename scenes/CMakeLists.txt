# The project's own scenes, generated at build time into ${CMAKE_BINARY_DIR}/bundled-scenes.
add_executable(srdh-scenegen generate_scenes.cc)
target_link_libraries(srdh-scenegen PRIVATE nlohmann_json::nlohmann_json PkgConfig::OIIO CLI11::CLI11)

set(SRDH_BUNDLED_SCENES "${CMAKE_BINARY_DIR}/bundled-scenes" CACHE INTERNAL "")
add_custom_command(
  OUTPUT "${SRDH_BUNDLED_SCENES}/room/scene.gltf"
  COMMAND srdh-scenegen --out "${SRDH_BUNDLED_SCENES}"
  DEPENDS srdh-scenegen
  COMMENT "Generating the bundled scenes into ${SRDH_BUNDLED_SCENES}")
add_custom_target(bundled_scenes ALL DEPENDS "${SRDH_BUNDLED_SCENES}/room/scene.gltf")
