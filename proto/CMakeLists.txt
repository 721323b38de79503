# srdh.v1 and grpc.health.v1 (compiled in so that reflection can describe the health
# service: Debian's gRPC serves it without a descriptor), generated with protoc and the gRPC C++ plugin.
set(SRDH_HEALTH_PROTO_DIR /usr/share/grpc-proto)
set(gen "${CMAKE_CURRENT_BINARY_DIR}")
set(srcs)
foreach(entry "${CMAKE_CURRENT_SOURCE_DIR}|srdh/v1/srdh" "${SRDH_HEALTH_PROTO_DIR}|grpc/health/v1/health")
  string(REPLACE "|" ";" parts "${entry}")
  list(GET parts 0 root)
  list(GET parts 1 stem)
  set(out "${gen}/${stem}.pb.cc" "${gen}/${stem}.pb.h" "${gen}/${stem}.grpc.pb.cc" "${gen}/${stem}.grpc.pb.h")
  add_custom_command(
    OUTPUT ${out}
    COMMAND protobuf::protoc --proto_path=${root} --cpp_out=${gen} --grpc_out=${gen}
            --plugin=protoc-gen-grpc=$<TARGET_FILE:gRPC::grpc_cpp_plugin> ${root}/${stem}.proto
    DEPENDS ${root}/${stem}.proto protobuf::protoc gRPC::grpc_cpp_plugin
    COMMENT "protoc ${stem}.proto")
  list(APPEND srcs "${gen}/${stem}.pb.cc" "${gen}/${stem}.grpc.pb.cc")
endforeach()
add_library(srdh_proto STATIC ${srcs})
target_include_directories(srdh_proto PUBLIC "$<BUILD_INTERFACE:${gen}>" "$<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}>"
                                              "$<INSTALL_INTERFACE:include>")
target_link_libraries(srdh_proto PUBLIC gRPC::grpc++ protobuf::libprotobuf)
target_compile_options(srdh_proto PRIVATE -Wno-unused-parameter)
install(DIRECTORY "${gen}/srdh" DESTINATION include FILES_MATCHING PATTERN "*.pb.h")
install(FILES srdh/v1/doorbell.h DESTINATION include/srdh/v1)
