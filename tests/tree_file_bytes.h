// The byte layout of a tree file (server/core/bvh/tree_file.h, format 2), for tests that
// damage or rewrite one.
#pragma once

#include <cstdint>
#include <cstring>
#include <string>

#include "core/util/sha256.h"

namespace srdh::testing {

inline constexpr size_t kTreeVersionOffset = 16;  // magic 8, format 4, SAH order 4
inline constexpr size_t kTreeFieldsSize = 112;    // the header before its checksum
inline constexpr size_t kTreeHeaderSize = 176;    // with it
inline constexpr size_t kTreeDigestSize = 64;

inline std::string Sha256Hex(const std::string& bytes) {
  Sha256 h;
  h.Update(bytes.data(), bytes.size());
  return h.HexDigest();
}

/// `format2` rewritten as format 1 wrote it: the same fields under "SRDHTRE1", no header
/// checksum, the whole-file checksum over the rest.
inline std::string AsFormat1(const std::string& format2) {
  std::string f = format2.substr(0, kTreeFieldsSize);
  f[7] = '1';
  uint32_t one = 1;
  std::memcpy(&f[8], &one, 4);
  f += format2.substr(kTreeHeaderSize, format2.size() - kTreeHeaderSize - kTreeDigestSize);
  return f + Sha256Hex(f);
}

}  // namespace srdh::testing
