// Binary glTF (.glb, one file) through the loader the server uses.
#include "core/scene/loaders.h"
#include "fuzz_util.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  srdh::MemoryFileSource source({{"scene.glb", std::string(reinterpret_cast<const char*>(data), size)}});
  (void)srdh::LoadScene(source, "scene.glb", srdh::fuzz::FuzzLimits());
  return 0;
}
