# srdh.v1: the generated gRPC stubs (srdh_pb2, srdh_pb2_grpc) land here at build time.
