#include "engine/tokens.h"

#include <fstream>
#include <sstream>
#include <vector>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "core/util/sha256.h"

namespace srdh::service {

std::string TokenTable::Digest(const std::string& token) {
  Sha256 h;
  h.Update(token.data(), token.size());
  return h.HexDigest();
}

const char* RoleName(Role r) {
  switch (r) {
    case Role::kQuery: return "query";
    case Role::kWrite: return "write";
    case Role::kAdmin: return "admin";
  }
  return "?";
}

absl::StatusOr<TokenTable> TokenTable::Parse(const std::string& text, const std::string& source) {
  TokenTable t;
  int line_number = 0;
  for (absl::string_view raw : absl::StrSplit(text, '\n')) {
    ++line_number;
    std::string line(raw.substr(0, raw.find('#')));
    std::vector<std::string> words = absl::StrSplit(line, absl::ByAnyChar(" \t\r"), absl::SkipEmpty());
    if (words.empty()) continue;
    if (words.size() != 2)
      return absl::InvalidArgumentError(absl::StrCat(source, ": line ", line_number, ": expected 'TOKEN ROLE', got ", words.size(), " words"));
    std::string role = absl::AsciiStrToLower(words[1]);
    Role r;
    if (role == "query") r = Role::kQuery;
    else if (role == "write") r = Role::kWrite;
    else if (role == "admin") r = Role::kAdmin;
    else return absl::InvalidArgumentError(absl::StrCat(source, ": line ", line_number, ": role '", words[1], "' is not query, write or admin"));
    if (words[0].size() < 16)
      return absl::InvalidArgumentError(absl::StrCat(source, ": line ", line_number, ": token shorter than 16 characters"));
    if (!t.role_of_digest_.emplace(Digest(words[0]), r).second)
      return absl::InvalidArgumentError(absl::StrCat(source, ": line ", line_number, ": token listed twice"));
  }
  if (t.role_of_digest_.empty()) return absl::InvalidArgumentError(absl::StrCat(source, ": no tokens"));
  return t;
}

absl::StatusOr<TokenTable> TokenTable::Load(const std::string& path) {
  std::ifstream in(path);
  if (!in) return absl::NotFoundError(absl::StrCat(path, ": cannot read the token file"));
  std::stringstream ss;
  ss << in.rdbuf();
  return Parse(ss.str(), path);
}

std::optional<Role> TokenTable::Lookup(const std::string& token) const { return LookupDigest(Digest(token)); }

std::optional<Role> TokenTable::LookupDigest(const std::string& digest) const {
  auto it = role_of_digest_.find(digest);
  if (it == role_of_digest_.end()) return std::nullopt;
  return it->second;
}

absl::Status Authorizer::CheckAuthorization(const std::string& value, Role needed, const char* what) const {
  if (!enabled_) return absl::OkStatus();
  return AuthenticateAuthorization(value, needed, what).status();
}

absl::StatusOr<Caller> Authorizer::AuthenticateAuthorization(const std::string& value, Role needed, const char* what) const {
  if (!enabled_) return Caller{Role::kAdmin, "peer unknown"};
  constexpr absl::string_view kBearer = "Bearer ";
  if (!absl::StartsWithIgnoreCase(value, kBearer))
    return absl::UnauthenticatedError(absl::StrCat(what, ": the authorization is not 'Bearer TOKEN'"));
  std::string digest = TokenTable::Digest(value.substr(kBearer.size()));
  std::optional<Role> role = tokens_.LookupDigest(digest);
  if (!role) return absl::UnauthenticatedError(absl::StrCat(what, ": unknown token"));
  if (static_cast<int>(*role) < static_cast<int>(needed))
    return absl::PermissionDeniedError(absl::StrCat(what, " needs the ", RoleName(needed), " role; this token has ", RoleName(*role)));
  return Caller{*role, absl::StrCat("token sha256:", digest.substr(0, 12))};
}

}  // namespace srdh::service
