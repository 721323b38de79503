// The process-wide Embree device and the per-thread float mode Embree wants.
#pragma once

#include <embree3/rtcore.h>

#include "absl/status/statusor.h"

namespace srdh {

/// One device for the process, created on first use (thread-safe). Embree errors reported
/// through its callback are kept per thread and read by EmbreeError().
absl::StatusOr<RTCDevice> SharedEmbreeDevice();

/// Forgets an error left on this thread by an earlier call, so that it is not blamed on the
/// next one. Call where an Embree operation starts.
void ClearEmbreeError();

/// The last error Embree reported on this thread, as a status (OK if none since last call).
absl::Status TakeEmbreeError(const char* what);

/// Flush-to-zero and denormals-are-zero on this thread (what Embree asks for around its
/// traversal) for the scope's lifetime; the thread's previous MXCSR is restored after it, so
/// work that follows on the same thread (a gRPC handler parsing a scene) sees denormals.
class FlushToZeroScope {
 public:
  FlushToZeroScope();
  ~FlushToZeroScope();
  FlushToZeroScope(const FlushToZeroScope&) = delete;
  FlushToZeroScope& operator=(const FlushToZeroScope&) = delete;

 private:
  unsigned int saved_;
};

/// Denormals honoured, neither flushed nor read as zero, on this thread for the scope's lifetime
/// (the previous MXCSR restored after): for the checks and moves of rays on a thread whose owner
/// flushes them (Dr.Jit's workers do), where a denormal direction must still count as non-zero
/// and be rescaled (core/scene/frame.h), as on any other thread.
class DenormalsScope {
 public:
  DenormalsScope();
  ~DenormalsScope();
  DenormalsScope(const DenormalsScope&) = delete;
  DenormalsScope& operator=(const DenormalsScope&) = delete;

 private:
  unsigned int saved_;
};

}  // namespace srdh
