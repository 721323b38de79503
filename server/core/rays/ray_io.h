// .rays and .occ files (docs/design.md, "Wire and file formats"), and ray validation.
#pragma once

#include <cstdint>
#include <span>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "core/ray.h"

namespace srdh {

/// Checks each ray as docs/design.md requires: finite origin and direction, each component at most
/// 1.844e18 in magnitude (Embree's FLT_LARGE), non-zero direction, 0 <= tmin <= tmax (tmax may
/// be +inf, not NaN). The message names the first bad ray's
/// index and what is wrong with it. Rays are checked once here, so the traversal loop has
/// no error path.
absl::Status ValidateRays(std::span<const Ray> rays);

/// Parses a batch of 32-byte records, then ValidateRays. `what` names the source in messages.
absl::StatusOr<std::vector<Ray>> ParseRays(std::span<const uint8_t> bytes, const std::string& what);

absl::StatusOr<std::vector<Ray>> ReadRaysFile(const std::string& path);

/// Writes atomically: a temporary file beside `path`, flushed, then renamed.
absl::Status WriteRaysFile(const std::string& path, std::span<const Ray> rays);

/// One byte per ray, 1 = occluded.
absl::StatusOr<std::vector<uint8_t>> ReadOccFile(const std::string& path);
absl::Status WriteOccFile(const std::string& path, std::span<const uint8_t> occluded);

/// Reads a whole file; also used for sidecars such as ref64.dc.
absl::StatusOr<std::vector<uint8_t>> ReadFileBytes(const std::string& path);
absl::Status WriteFileAtomically(const std::string& path, std::span<const uint8_t> bytes);

}  // namespace srdh
