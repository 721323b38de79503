// The wide tree's bit encoding, in one place: the direction octant, the child reference (an
// inner node's index, or a leaf's run of triangle packs) and the per-octant order word. The
// collapse (wide_build.cc), the validator (wide_validate.cc), the tree bundle's reader and
// every wide kernel (core/simd) read and write these bits through this header only.
//
// Every helper is constexpr (or plain inline) and always inlined: the kernels include this
// header from translation units compiled once per SIMD path, and an out-of-line copy emitted
// with one path's instructions could be picked by the linker for another
// (core/simd/wide_kernels_impl.h). Inlined, each helper is the shift or mask it names.
#pragma once

#include <concepts>
#include <cstdint>

#define SRDH_WIDE_INLINE __attribute__((always_inline)) inline

namespace srdh {

// ---------------------------------------------------------------------------------------
// Direction octants: bit a set when the ray's direction on axis a is negative (its sign bit
// set, so -0 counts as negative).

inline constexpr int kOctants = 8;

/// The octant bit of axis `axis` when the direction on it is negative (`neg`), else 0.
SRDH_WIDE_INLINE constexpr uint32_t OctantBit(bool neg, int axis) { return (neg ? 1u : 0u) << axis; }

/// The octant of a direction whose x, y, z are negative as given.
SRDH_WIDE_INLINE constexpr uint32_t DirectionOctant(bool neg_x, bool neg_y, bool neg_z) {
  return OctantBit(neg_x, 0) | OctantBit(neg_y, 1) | OctantBit(neg_z, 2);
}

/// Whether rays of `octant` go towards negative `axis`. (Any integer type: the kernels'
/// loops keep theirs, so the shift compiles as they had it.)
template <std::integral Octant>
SRDH_WIDE_INLINE constexpr bool OctantNegative(Octant octant, int axis) {
  return (octant >> axis) & 1;
}

static_assert(DirectionOctant(false, false, false) == 0 && DirectionOctant(true, true, true) == kOctants - 1);
static_assert(DirectionOctant(true, false, false) == 1 && DirectionOctant(false, true, false) == 2 &&
              DirectionOctant(false, false, true) == 4);
static_assert(OctantNegative(5, 0) && !OctantNegative(5, 1) && OctantNegative(5, 2));

// ---------------------------------------------------------------------------------------
// Child references (WideNode::child, OccluderLeaf::ref), 32 bits:
//   inner node: bit 31 clear, bits 0..30 the node's index in WideBvh::nodes;
//   leaf:       bit 31 set (kWideLeafBit), bits 24..30 its pack count (1..kWideMaxPacks),
//               bits 0..23 its first pack in WideBvh::packs (at most kWideMaxFirstPack);
//   unused slot: kWideEmpty (all ones; never reached: its box is empty).
// kWideEmpty also marks an unused lane of a TrianglePack's ids.

inline constexpr uint32_t kWideLeafBit = 0x80000000u;
inline constexpr int kWideLeafPackShift = 24;
inline constexpr uint32_t kWideMaxPacks = 127;
inline constexpr uint32_t kWideMaxFirstPack = (1u << kWideLeafPackShift) - 1;
inline constexpr uint32_t kWideEmpty = 0xffffffffu;

/// Whether a child reference names a leaf (kWideEmpty has the bit too: test slots past
/// WideNode::count apart).
SRDH_WIDE_INLINE constexpr bool IsWideLeaf(uint32_t ref) { return (ref & kWideLeafBit) != 0; }

/// The reference of a leaf whose `packs` (1..kWideMaxPacks) triangle packs start at `first`
/// (<= kWideMaxFirstPack); the caller checks both bounds.
SRDH_WIDE_INLINE constexpr uint32_t WideLeafRef(uint32_t first, uint32_t packs) {
  return kWideLeafBit | (packs << kWideLeafPackShift) | first;
}

/// A leaf reference's first triangle pack.
SRDH_WIDE_INLINE constexpr uint32_t LeafFirstPack(uint32_t ref) { return ref & kWideMaxFirstPack; }

/// A leaf reference's number of triangle packs.
SRDH_WIDE_INLINE constexpr uint32_t LeafPackCount(uint32_t ref) { return (ref >> kWideLeafPackShift) & kWideMaxPacks; }

static_assert(kWideMaxFirstPack == 0xffffffu, "bits 0..23: the first pack");
static_assert(kWideMaxPacks << kWideLeafPackShift == 0x7f000000u, "bits 24..30: the pack count");
static_assert(((kWideMaxPacks << kWideLeafPackShift) & kWideLeafBit) == 0 &&
              ((kWideMaxPacks << kWideLeafPackShift) & kWideMaxFirstPack) == 0, "the three fields do not overlap");
static_assert(LeafFirstPack(WideLeafRef(kWideMaxFirstPack, kWideMaxPacks)) == kWideMaxFirstPack &&
              LeafPackCount(WideLeafRef(kWideMaxFirstPack, kWideMaxPacks)) == kWideMaxPacks &&
              LeafFirstPack(WideLeafRef(12345, 3)) == 12345 && LeafPackCount(WideLeafRef(12345, 3)) == 3);
static_assert(IsWideLeaf(WideLeafRef(0, 1)) && !IsWideLeaf(kWideLeafBit - 1) && IsWideLeaf(kWideEmpty));

// ---------------------------------------------------------------------------------------
// Order words (WideNode::orders): per octant, the order in which the binary traversal
// reaches a W-wide node's children. Position k (0 first) holds a slot in bits
// kSlotBits*k .. kSlotBits*k + kSlotBits-1; all W positions are filled (positions past the
// node's children name its unused slots, in order), so every word is a permutation of
// 0..W-1 and a traversal may read all W. The word of octant o is kBytes bytes,
// little-endian, at orders[kBytes * o]: 8 one-byte words for wide4 (2 bits x 4), 8 three-byte
// words for wide8 (3 bits x 8), in the padding the node's 64-byte alignment leaves anyway.

template <int W>
struct WideOrder {
  static_assert(W == 4 || W == 8);
  static constexpr int kSlotBits = W == 8 ? 3 : 2;
  static constexpr uint32_t kSlotMask = W - 1;
  static constexpr int kBytes = W == 8 ? 3 : 1;  ///< per octant
  static constexpr int kArrayBytes = kOctants * kBytes;

  /// The slot at position k of `word`.
  SRDH_WIDE_INLINE static constexpr uint32_t Slot(uint32_t word, int k) { return (word >> (kSlotBits * k)) & kSlotMask; }
  /// The bits that put `slot` at position k.
  SRDH_WIDE_INLINE static constexpr uint32_t AtPosition(uint32_t slot, int k) { return slot << (kSlotBits * k); }
  /// The bits of positions 0..count-1.
  SRDH_WIDE_INLINE static constexpr uint32_t FirstPositions(int count) { return (1u << (kSlotBits * count)) - 1; }

  /// Octant o's word, exactly (its kBytes bytes).
  SRDH_WIDE_INLINE static constexpr uint32_t Read(const uint8_t (&orders)[kArrayBytes], uint32_t octant) {
    uint32_t word = 0;
    for (int b = 0; b < kBytes; ++b) word |= uint32_t(orders[kBytes * octant + b]) << (8 * b);
    return word;
  }
  /// Stores octant o's word (its low kBytes bytes).
  SRDH_WIDE_INLINE static constexpr void Write(uint8_t (&orders)[kArrayBytes], uint32_t octant, uint32_t word) {
    for (int b = 0; b < kBytes; ++b) orders[kBytes * octant + b] = static_cast<uint8_t>(word >> (8 * b));
  }
  /// The kernels' load of octant o's word: one 4-byte load for wide8, whose top byte belongs
  /// to the next word, or for octant 7 to the node's `count` (the orders array is never the
  /// last member of a node), so only bits 0..3W-1 (what Slot reads for k < W) are the word's.
  template <std::integral Octant>
  SRDH_WIDE_INLINE static uint32_t Load(const uint8_t (&orders)[kArrayBytes], Octant octant) {
    if constexpr (W == 8) {
      uint32_t word;
      __builtin_memcpy(&word, orders + kBytes * octant, 4);
      return word;
    } else {
      return orders[octant];
    }
  }
};

static_assert(WideOrder<4>::kSlotBits * 4 <= 8 * WideOrder<4>::kBytes && WideOrder<8>::kSlotBits * 8 <= 8 * WideOrder<8>::kBytes,
              "a word holds all W positions");
static_assert((1u << WideOrder<4>::kSlotBits) == 4 && (1u << WideOrder<8>::kSlotBits) == 8, "a position holds any slot");
static_assert(WideOrder<8>::Slot(WideOrder<8>::AtPosition(5, 7) | WideOrder<8>::AtPosition(2, 0), 7) == 5 &&
              WideOrder<8>::Slot(WideOrder<8>::AtPosition(5, 7) | WideOrder<8>::AtPosition(2, 0), 0) == 2);
static_assert(WideOrder<4>::FirstPositions(4) == 0xffu && WideOrder<8>::FirstPositions(8) == 0xffffffu);

}  // namespace srdh

#undef SRDH_WIDE_INLINE
