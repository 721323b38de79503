// Tokens and roles without gRPC: the --auth-tokens table, and the check of an authorization
// value ("Bearer TOKEN"). The gRPC side (rpc/auth.h) reads the value from a call's metadata
// and decides the role each method needs; the HTTP side (http/http_endpoint.h) reads it from
// a header. Both check it here.
#pragma once

#include <map>
#include <optional>
#include <string>

#include "absl/status/statusor.h"

namespace srdh::service {

/// What a token may do. Each role includes the ones below it: admin > write > query. Which
/// srdh.v1 method needs which role is the table in rpc/auth.cc (MethodRoles()).
enum class Role {
  kQuery = 1,  ///< Occluded, Intersect (and streams), ListScenes, GetScene, GetStats, WatchRebuild
  kWrite = 2,  ///< UploadScene, SubmitRays, Rebuild
  kAdmin = 3,  ///< DeleteScene
};

const char* RoleName(Role r);

/// The token table of --auth-tokens: one `TOKEN ROLE` pair a line, '#' starts a comment.
/// Tokens are kept only as SHA-256 digests, so a lookup does not compare secrets byte by byte.
class TokenTable {
 public:
  /// Parses the file's text; errors name the line. `source` names it in messages.
  static absl::StatusOr<TokenTable> Parse(const std::string& text, const std::string& source);
  static absl::StatusOr<TokenTable> Load(const std::string& path);

  size_t size() const { return role_of_digest_.size(); }
  /// The role of a presented token, or nullopt.
  std::optional<Role> Lookup(const std::string& token) const;
  /// The SHA-256 of a token, as 64 hex digits: the table's key, and what names a caller.
  static std::string Digest(const std::string& token);
  /// The role of a token given by its Digest, or nullopt.
  std::optional<Role> LookupDigest(const std::string& digest) const;

 private:
  std::map<std::string, Role> role_of_digest_;
};

/// Who made a call, once it passed the check.
struct Caller {
  /// The token's role; admin when the server has no tokens (every call is allowed then).
  Role role = Role::kAdmin;
  /// The caller's name for per-client bounds and log lines, never a secret: with tokens
  /// "token sha256:" and the first 12 hex digits of the token's digest; without, "peer " and
  /// the client's address without its port (every connection from one host is one client).
  std::string identity;
};

/// Checks authorization values against a token table; with no table every call is allowed.
class Authorizer {
 public:
  Authorizer() = default;
  explicit Authorizer(TokenTable tokens) : tokens_(std::move(tokens)), enabled_(true) {}
  bool enabled() const { return enabled_; }

  /// OK when the value ("Bearer TOKEN") names a token of at least `needed`; UNAUTHENTICATED
  /// when it is malformed or the token unknown; PERMISSION_DENIED when its role is too low.
  /// `what` names the call in the message.
  absl::Status CheckAuthorization(const std::string& value, Role needed, const char* what) const;
  /// CheckAuthorization, and on OK the caller (its identity is the token's).
  absl::StatusOr<Caller> AuthenticateAuthorization(const std::string& value, Role needed, const char* what) const;

 private:
  TokenTable tokens_;
  bool enabled_ = false;
};

}  // namespace srdh::service
