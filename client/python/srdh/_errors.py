"""srdh.Error and the wrapper that turns a gRPC error into one."""
import grpc


class Error(Exception):
    """A failed call: `code` is the gRPC status code, the message the server's."""

    def __init__(self, code: grpc.StatusCode, message: str):
        super().__init__(f"{code.name}: {message}")
        self.code = code
        self.message = message


def _call(fn, *args, **kwargs):
    try:
        return fn(*args, **kwargs)
    except grpc.RpcError as e:  # noqa: PERF203
        raise Error(e.code(), e.details() or "") from None
