# Mitsuba 3 through srdh.mitsuba (the Python package's `mitsuba` extra, in .venv:
# deploy/install-python.sh): each scene rendered twice with one seed, shadow rays answered by
# Mitsuba's scene.ray_test and by a real srdh-server, the two compared ray by ray and pixel by
# pixel, disagreements checked against the double-precision reference
# (srdh-reference-verdicts). Each test skips with one line without Mitsuba; mitsuba_scene_test
# also without SRDH_SCENES.
add_executable(srdh-reference-verdicts reference_verdicts.cc)
target_link_libraries(srdh-reference-verdicts PRIVATE srdh_core srdh_test_support)

foreach(half cornell scene)
  add_test(NAME mitsuba_${half}_test
           COMMAND ${CMAKE_SOURCE_DIR}/.venv/bin/python ${CMAKE_CURRENT_SOURCE_DIR}/mitsuba_render_test.py ${half})
  set_tests_properties(mitsuba_${half}_test PROPERTIES SKIP_RETURN_CODE 77 TIMEOUT 600
    ENVIRONMENT "SRDH_SERVER_BIN=$<TARGET_FILE:srdh-server>;SRDH_REFERENCE_VERDICTS=$<TARGET_FILE:srdh-reference-verdicts>")
endforeach()
