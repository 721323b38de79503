// A 64-bit mixing function for seeding reproducible per-ray and per-pixel streams.
#pragma once

#include <cstdint>

namespace srdh {

/// splitmix64's finaliser (Steele, Lea, Flood, "Fast Splittable Pseudorandom Number
/// Generators", 2014): a bijection that spreads nearby inputs far apart.
inline uint64_t SplitMix64(uint64_t z) {
  z += 0x9e3779b97f4a7c15ull;
  z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ull;
  z = (z ^ (z >> 27)) * 0x94d049bb133111ebull;
  return z ^ (z >> 31);
}

}  // namespace srdh
