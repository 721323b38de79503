// OBJ (+ scene.mtl + alpha.png) through the loader the server uses.
#include "core/scene/loaders.h"
#include "fuzz_util.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  auto files = srdh::fuzz::SplitFiles(data, size, {"scene.obj", "scene.mtl", "alpha.png"});
  srdh::MemoryFileSource source(std::move(files));
  (void)srdh::LoadScene(source, "scene.obj", srdh::fuzz::FuzzLimits());
  return 0;
}
