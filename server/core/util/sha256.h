// SHA-256 (FIPS 180-4), for content-addressed scene ids. No package of the stack ships one.
#pragma once

#include <array>
#include <cstddef>
#include <cstdint>
#include <string>

namespace srdh {

/// Incremental SHA-256.
class Sha256 {
 public:
  Sha256();
  void Update(const void* data, size_t size);
  /// The digest as 64 lowercase hex digits. Call once.
  std::string HexDigest();

 private:
  void Block(const uint8_t* p);
  std::array<uint32_t, 8> h_;
  uint8_t buf_[64];
  size_t buf_len_ = 0;
  uint64_t total_ = 0;
};

}  // namespace srdh
