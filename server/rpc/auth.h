// Tokens on the gRPC side: `authorization: Bearer TOKEN` metadata, checked against the role
// each srdh.v1 method needs. That role is one table (MethodRoles()), and SrdhService::Admit
// applies it, before a handler does anything. grpc.health.v1 stays open (it is not ours);
// reflection is a server flag. The token table and roles themselves: engine/tokens.h.
#pragma once

#include <grpcpp/grpcpp.h>

#include <optional>
#include <span>
#include <string>
#include <string_view>

#include "absl/status/statusor.h"
#include "engine/tokens.h"

namespace srdh::service {

/// One srdh.v1.Srdh method and the role it needs. `stream`: it holds a stream open (a
/// client or server stream), so it counts against --max-streams-per-client.
struct MethodRole {
  const char* method;
  Role role;
  bool stream;
};

/// Every method of srdh.v1.Srdh, once (rpc_test walks the service's descriptor).
std::span<const MethodRole> MethodRoles();
/// The entry of `method` ("Occluded"), or null for a name that is not a method.
const MethodRole* FindMethodRole(std::string_view method);

/// Who made the call when its token has at least `needed`: UNAUTHENTICATED when the token is
/// missing, malformed or unknown; PERMISSION_DENIED when its role is too low. `what` names
/// the rpc in the message. Without tokens, admin, named by the peer's host.
absl::StatusOr<Caller> Authenticate(const Authorizer& auth, const grpc::ServerContext* ctx, Role needed, const char* what);

/// A peer address as gRPC writes it ("ipv4:10.0.0.7:51234", "ipv6:[::1]:51234", "unix:/run/s")
/// without its port: the host that connected.
std::string PeerHost(const std::string& peer);

/// Whether `listen` (host:port, [v6]:port or unix:path) binds only the loopback interface.
bool IsLoopbackListen(const std::string& listen);

}  // namespace srdh::service
