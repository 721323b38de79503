// A stored scene's manifest.json, as the server reads it at start-up.
#include "store/scene_store.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  (void)srdh::service::ParseManifest(std::string(reinterpret_cast<const char*>(data), size), "abc");
  return 0;
}
