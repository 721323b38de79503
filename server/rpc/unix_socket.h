// A unix-socket --listen (unix:/path): the path checked before gRPC binds it, its mode set
// once it is bound, and the socket removed at shutdown (docs/service.md, "Unix sockets").
#pragma once

#include <sys/types.h>

#include <string>

#include "absl/status/statusor.h"

namespace srdh::service {

/// The path of a unix: --listen ("unix:/run/srdh.sock" or "unix:///run/srdh.sock"), or "" for
/// any other address.
std::string UnixSocketPath(const std::string& listen);

/// Before binding: FAILED_PRECONDITION when `path` exists and is not a socket (gRPC would fail
/// to bind, or a later cleanup would remove what is not ours), ALREADY_EXISTS when a server
/// answers on it; a stale socket that nothing answers on is removed.
absl::Status PrepareUnixSocket(const std::string& path);

/// After binding: `mode` set on the socket (it was created under the server's umask 0077, so
/// it is never wider than 0700 before this). Returns its inode, for RemoveUnixSocket.
absl::StatusOr<ino_t> SecureUnixSocket(const std::string& path, mode_t mode);

/// At shutdown: removes the socket when it is still the one bound here (same inode).
void RemoveUnixSocket(const std::string& path, ino_t inode);

/// "0600" (octal, at most 0777) as a mode; INVALID_ARGUMENT otherwise.
absl::StatusOr<mode_t> ParseSocketMode(const std::string& text);

}  // namespace srdh::service
