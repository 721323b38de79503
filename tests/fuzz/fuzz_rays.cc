// The ray parser and validator (every batch of every rpc, and .rays files).
#include "core/rays/ray_io.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  (void)srdh::ParseRays({data, size}, "fuzz");
  return 0;
}
