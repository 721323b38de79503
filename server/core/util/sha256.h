// SHA-256 (FIPS 180-4), for content-addressed scene ids and the store's checksums: OpenSSL's
// EVP implementation, which takes the CPU's SHA extensions where it has them.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>

namespace srdh {

/// Incremental SHA-256.
class Sha256 {
 public:
  Sha256();
  ~Sha256();
  Sha256(const Sha256&) = delete;
  Sha256& operator=(const Sha256&) = delete;
  void Update(const void* data, size_t size);
  /// The digest as 64 lowercase hex digits. Call once.
  std::string HexDigest();

 private:
  void* ctx_;  // EVP_MD_CTX
};

}  // namespace srdh
