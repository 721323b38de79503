#include "ref_fixture.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <map>
#include <memory>
#include <mutex>

#include "core/bvh/sah_builder.h"
#include "core/embree/embree_scene.h"
#include "core/rays/ray_io.h"
#include "core/workload/shadow_rays.h"
#include "core/workload/view.h"
#include "core/scene/loaders.h"
#include "test_env.h"

namespace srdh::testing {
namespace {

template <typename T>
T Must(absl::StatusOr<T> v, const std::string& what) {
  if (!v.ok()) {
    ADD_FAILURE() << what << ": " << v.status();
    return T{};
  }
  return *std::move(v);
}

RefFixture FromSharedFiles(const std::string& name) {
  RefFixture f;
  f.name = name;
  f.dir = SharedScenes() + "/" + name;
  f.rays = Must(ReadRaysFile(f.dir + "/ref64.rays"), f.dir);
  f.ref = Must(ReadOccFile(f.dir + "/ref64.occ"), f.dir);
  f.dc = Must(ReadFileBytes(f.dir + "/ref64.dc"), f.dir);
  EXPECT_EQ(f.rays.size(), f.ref.size()) << f.dir;
  EXPECT_EQ(f.rays.size(), f.dc.size()) << f.dir;
  return f;
}

RefFixture Generated(const std::string& name) {
  RefFixture f;
  f.name = name;
  f.dir = BundledScenes() + "/" + name;
  absl::StatusOr<Scene> scene = LoadScene(f.dir);
  if (!scene.ok()) {
    ADD_FAILURE() << f.dir << ": " << scene.status();
    return f;
  }
  Bvh bvh = Must(BuildSahBvh(*scene), f.dir);
  View view = Must(LoadView(f.dir + "/view.json"), f.dir);
  f.rays = Must(GenerateShadowRays(*scene, bvh, view, {.resolution = 64}), f.dir).rays;
  f.rays.resize(std::min<size_t>(f.rays.size(), 4096));  // as many as ref64 holds
  auto embree = Must(EmbreeScene::Create(*scene, {.robust = true}), f.dir);
  for (const Ray& r : f.rays) {
    bool base = embree->Occluded1(r);
    bool flips = false;
    float eps = 1e-5f * Length(r.dir);
    for (int axis = 0; axis < 3; ++axis)
      for (float sign : {-1.0f, 1.0f}) {
        Ray n = r;
        n.dir[axis] += sign * eps;
        flips |= embree->Occluded1(n) != base;
      }
    f.ref.push_back(base);
    f.dc.push_back(flips);
  }
  return f;
}

}  // namespace

std::string RefFixture::RayBytes() const {
  return std::string(reinterpret_cast<const char*>(rays.data()), rays.size() * sizeof(Ray));
}

size_t RefFixture::WrongAnswers(const std::vector<uint8_t>& occluded) const {
  EXPECT_EQ(ref.size(), occluded.size()) << name;
  size_t wrong = 0;
  for (size_t i = 0; i < ref.size() && i < occluded.size(); ++i) wrong += !dc[i] && occluded[i] != ref[i];
  return wrong;
}

void RefFixture::WriteFiles(const std::string& out) const {
  EXPECT_TRUE(WriteRaysFile(out + "/ref64.rays", rays).ok());
  EXPECT_TRUE(WriteOccFile(out + "/ref64.occ", ref).ok());
  EXPECT_TRUE(WriteFileAtomically(out + "/ref64.dc", dc).ok());
}

const RefFixture& LoadRefFixture(const std::string& name) {
  static std::mutex mu;
  static std::map<std::string, std::unique_ptr<RefFixture>> cache;
  std::lock_guard lock(mu);
  auto& slot = cache[name];
  if (!slot) {
    const auto& bundled = BundledSceneNames();
    bool is_bundled = std::find(bundled.begin(), bundled.end(), name) != bundled.end();
    slot = std::make_unique<RefFixture>(is_bundled ? Generated(name) : FromSharedFiles(name));
  }
  return *slot;
}

const RefFixture& SharedOrBundled(const std::string& shared, const std::string& bundled) {
  return LoadRefFixture(HaveSharedScenes() ? shared : bundled);
}

}  // namespace srdh::testing
