// SHA-256 against FIPS 180-4's examples, fed whole and in uneven pieces: scene ids and the
// store's checksums depend on it.
#include <gtest/gtest.h>

#include <string>

#include "core/util/sha256.h"

namespace srdh {
namespace {

std::string Hash(const std::string& s, size_t piece) {
  Sha256 h;
  for (size_t at = 0; at < s.size(); at += piece) h.Update(s.data() + at, std::min(piece, s.size() - at));
  return h.HexDigest();
}

TEST(Sha256Test, MatchesTheStandardsExamplesWholeAndInPieces) {
  const std::string million(1000000, 'a');
  for (size_t piece : {size_t{1} << 30, size_t{1}, size_t{63}, size_t{65}, size_t{4099}}) {
    EXPECT_EQ(Hash("", piece), "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855");
    EXPECT_EQ(Hash("abc", piece), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
    EXPECT_EQ(Hash("abcdbcdecdefdefgefghfghighijhijkijkljklmklmnlmnomnopnopq", piece),
              "248d6a61d20638b8e5c026930c3e6039a33ce45964ff2167f6ecedd419db06c1");
    if (piece >= 63) EXPECT_EQ(Hash(million, piece), "cdc76e5c9914fb9281a1c7e284d73e67f1809a48a497200e046d39ccc7112cd0");
  }
}

}  // namespace
}  // namespace srdh
