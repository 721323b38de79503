#include "rpc/auth.h"

#include <algorithm>
#include <iterator>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"

namespace srdh::service {
namespace {

// The one table of who may call what (docs/security.md, "TLS and tokens").
constexpr MethodRole kMethodRoles[] = {
    {"UploadScene", Role::kWrite, true},      {"ListScenes", Role::kQuery, false},
    {"GetScene", Role::kQuery, false},        {"DeleteScene", Role::kAdmin, false},
    {"Occluded", Role::kQuery, false},        {"OccludedStream", Role::kQuery, true},
    {"Intersect", Role::kQuery, false},       {"IntersectStream", Role::kQuery, true},
    {"SubmitRays", Role::kWrite, true},       {"Rebuild", Role::kWrite, false},
    {"WatchRebuild", Role::kQuery, true},     {"GetStats", Role::kQuery, false},
    {"RegisterRegion", Role::kWrite, true},   {"WatchTree", Role::kQuery, true},
    {"ReportTraffic", Role::kQuery, false},
};

}  // namespace

std::span<const MethodRole> MethodRoles() { return kMethodRoles; }

const MethodRole* FindMethodRole(std::string_view method) {
  auto it = std::find_if(std::begin(kMethodRoles), std::end(kMethodRoles), [&](const MethodRole& m) { return m.method == method; });
  return it == std::end(kMethodRoles) ? nullptr : &*it;
}

absl::StatusOr<Caller> Authenticate(const Authorizer& auth, const grpc::ServerContext* ctx, Role needed, const char* what) {
  if (!auth.enabled()) return Caller{Role::kAdmin, absl::StrCat("peer ", PeerHost(ctx->peer()))};
  const auto& md = ctx->client_metadata();
  auto it = md.find("authorization");
  if (it == md.end())
    return absl::UnauthenticatedError(absl::StrCat(what, ": no token; send 'authorization: Bearer TOKEN' metadata (srdh --token or $SRDH_TOKEN)"));
  return auth.AuthenticateAuthorization(std::string(it->second.data(), it->second.size()), needed, what);
}

std::string PeerHost(const std::string& peer) {
  if (absl::StartsWith(peer, "unix:") || peer.empty()) return peer.empty() ? "unknown" : peer;
  size_t colon = peer.rfind(':');
  size_t scheme = peer.find(':');
  if (colon == std::string::npos || colon == scheme) return peer;  // no port
  std::string host = peer.substr(scheme + 1, colon - scheme - 1);
  if (host.size() >= 2 && host.front() == '[' && host.back() == ']') host = host.substr(1, host.size() - 2);
  return host;
}

bool IsLoopbackListen(const std::string& listen) {
  if (absl::StartsWith(listen, "unix:")) return true;
  std::string host = listen.substr(0, listen.rfind(':'));
  if (host.size() >= 2 && host.front() == '[' && host.back() == ']') host = host.substr(1, host.size() - 2);
  if (absl::StartsWith(listen, "ipv4:") || absl::StartsWith(listen, "ipv6:")) host = host.substr(5);
  return host == "localhost" || host == "::1" || absl::StartsWith(host, "127.");
}

}  // namespace srdh::service
