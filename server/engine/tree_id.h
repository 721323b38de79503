// The trees a query can name, with srdh.v1.Tree's values. The engine's one table of tree
// names; the registry (engine/query_engine.h) says which kinds serve each tree.
#pragma once

#include <cstddef>
#include <cstdint>

namespace srdh::service {

enum class TreeId : uint8_t { kAuto = 0, kSrdh = 1, kSah = 2, kEmbree = 3 };
/// One past the largest TreeId: statistics keep one set of counters per tree.
inline constexpr size_t kTreeIdCount = 4;
const char* TreeIdName(TreeId t);  ///< auto, srdh, sah, embree

}  // namespace srdh::service
