# The statistics report and the HTTP side's formats in process, linked without gRPC or rpc/.
srdh_test(report_test report_test.cc)
target_link_libraries(report_test PRIVATE srdh_http)
