# The gRPC side in process: tokens, the method-to-role table, conversion and the stats JSON.
srdh_test(rpc_test rpc_test.cc)
target_link_libraries(rpc_test PRIVATE srdh_rpc srdh_http)
