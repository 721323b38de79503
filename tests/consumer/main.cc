// consumer ADDRESS SCENE: uploads SCENE to the srdh-server at ADDRESS through the installed
// client library, asks about one ray that cannot be occluded and one that must be, and prints
// "ok" and the scene id.
#include <cstdio>
#include <cstring>
#include <string>

#include "client/client.h"

int main(int argc, char** argv) {
  if (argc != 3) return std::fprintf(stderr, "usage: consumer ADDRESS SCENE\n"), 2;
  auto c = srdh::client::Client::Connect(argv[1], {.call = {.timeout_seconds = 30}});
  if (!c.ok()) return std::fprintf(stderr, "connect: %s\n", std::string(c.status().message()).c_str()), 1;
  auto info = (*c)->Upload(argv[2]);
  if (!info.ok()) return std::fprintf(stderr, "upload: %s\n", std::string(info.status().message()).c_str()), 1;
  // Two rays (ox oy oz tmin dx dy dz tmax): a zero-length interval far outside the scene, and
  // one across the whole scene box through its centre.
  const auto& b = info->bounds();
  float cx = (b.min(0) + b.max(0)) / 2, cy = (b.min(1) + b.max(1)) / 2, cz = (b.min(2) + b.max(2)) / 2;
  float span = (b.max(0) - b.min(0)) + (b.max(1) - b.min(1)) + (b.max(2) - b.min(2));
  float rays[2][8] = {{cx + 10 * span, cy, cz, 0, 1, 0, 0, 1},
                      {cx, b.max(1) + span, cz, 0, 0, -1, 0, 3 * span}};
  std::string bytes(reinterpret_cast<const char*>(rays), sizeof(rays));
  auto r = (*c)->Occluded(info->scene_id(), bytes);
  if (!r.ok()) return std::fprintf(stderr, "occluded: %s\n", std::string(r.status().message()).c_str()), 1;
  bool far = srdh::client::Bit(r->occluded(), 0), through = srdh::client::Bit(r->occluded(), 1);
  if (far || !through) return std::fprintf(stderr, "wrong answers: %d %d\n", far, through), 1;
  std::printf("ok %s\n", info->scene_id().c_str());
  return 0;
}
