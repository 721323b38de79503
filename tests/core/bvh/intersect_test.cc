// The box and triangle tests at numerical edges, against Embree on the same rays.
#include <gtest/gtest.h>

#include <cmath>
#include <limits>

#include "core/bvh/intersect.h"
#include "core/bvh/sah_builder.h"
#include "core/bvh/traverse.h"
#include "core/embree/embree_scene.h"

namespace srdh {
namespace {

constexpr float kInf = std::numeric_limits<float>::infinity();

Node UnitBox() {
  Node n{};
  n.SetBox({{0, 0, 0}, {1, 1, 1}});
  n.count = 1;
  return n;
}

TEST(BoxTest, ZeroDirectionComponentsAndOriginOnAPlane) {
  Node box = UnitBox();
  struct Case { Ray ray; bool hit; };
  std::vector<Case> cases = {
      {{{0.5f, 0.5f, -1}, 0, {0, 0, 1}, kInf}, true},     // two zero components
      {{{0, 0.5f, -1}, 0, {0, 0, 1}, kInf}, true},        // origin on the x = 0 plane
      {{{1, 1, -1}, 0, {0, 0, 1}, kInf}, true},           // on an edge of the box
      {{{1.0001f, 0.5f, -1}, 0, {0, 0, 1}, kInf}, false}, // just outside, parallel
      {{{0, 0, 0}, 0, {1, 0, 0}, kInf}, true},            // starts on a corner
      {{{0.5f, 0.5f, 2}, 0, {0, 0, 1}, kInf}, false},     // box behind
      {{{0.5f, 0.5f, -1}, 0, {0, 0, 1}, 0.999f}, false},  // stops short
      {{{0.5f, 0.5f, -1}, 0, {0, 0, 1}, 1.0f}, true},     // ends exactly on the face
      {{{0.5f, 0.5f, -1}, 0, {-0.0f, -0.0f, 1}, kInf}, true},  // negative zeros
  };
  for (size_t i = 0; i < cases.size(); ++i) {
    RayPrecomp r(cases[i].ray);
    float t;
    bool hit = IntersectBox(box, r, r.tmax, &t);
    EXPECT_EQ(hit, cases[i].hit) << "case " << i;
    EXPECT_FALSE(std::isnan(t)) << "case " << i;
  }
}

/// A closed unit cube of 12 triangles.
Scene CubeScene() {
  Scene s;
  s.source = "cube";
  for (int i = 0; i < 8; ++i) s.positions.push_back({float(i & 1), float((i >> 1) & 1), float((i >> 2) & 1)});
  s.indices = {0, 2, 3, 0, 3, 1, 4, 5, 7, 4, 7, 6, 0, 4, 6, 0, 6, 2,
               1, 3, 7, 1, 7, 5, 0, 1, 5, 0, 5, 4, 2, 6, 7, 2, 7, 3};
  return s;
}

TEST(EdgeRaysTest, SameAnswersAsEmbree) {
  Scene scene = CubeScene();
  Bvh bvh = *BuildSahBvh(scene);
  auto embree = *EmbreeScene::Create(scene);
  std::vector<Ray> rays;
  // Axis-aligned rays (two zero components), tmax = +inf, through the inside of faces,
  // starting on a face plane (outside the cube's extent and inside it) and grazing nothing.
  for (float u : {0.25f, 0.5f, 0.75f})
    for (float v : {0.3f, 0.6f}) {
      rays.push_back({{u, v, -2}, 0, {0, 0, 1}, kInf});
      rays.push_back({{u, -2, v}, 0, {0, 1, 0}, kInf});
      rays.push_back({{-2, u, v}, 0, {1, 0, 0}, kInf});
      rays.push_back({{u, v, 0}, 0, {1, 0, 0}, kInf});    // on the z = 0 plane, inside the face
      rays.push_back({{u, 2, v}, 0, {0, 0, 1}, kInf});    // parallel, above the cube: miss
      rays.push_back({{u, v, -2}, 0, {0, 0, 1}, 1.5f});   // stops before the cube
      rays.push_back({{u, v, -2}, 0, {0.1f, 0, 1}, kInf}); // one zero component
      rays.push_back({{u, v, 3}, 0, {0, 0, -1}, kInf});
      rays.push_back({{u, v, 0.5f}, 0, {0, 0, 1}, kInf}); // from inside
    }
  std::vector<int> answers;
  for (const Ray& ray : rays) {
    FrontToBackKernel k;
    TraversalCounters c;
    bool ours = Occluded(bvh, scene, ray, k, c);
    EXPECT_EQ(ours, embree->Occluded1(ray)) << "o " << ray.org.x << " " << ray.org.y << " " << ray.org.z
                                            << " d " << ray.dir.x << " " << ray.dir.y << " " << ray.dir.z;
    EXPECT_GE(c.traversal_steps, 1u);
    answers.push_back(ours);
  }
  // Both answers occur, so the comparison above can fail.
  EXPECT_NE(std::count(answers.begin(), answers.end(), 1), 0);
  EXPECT_NE(std::count(answers.begin(), answers.end(), 0), 0);
}

TEST(TriangleTest, InclusiveIntervalAndBarycentrics) {
  Scene s;
  s.positions = {{0, 0, 0}, {1, 0, 0}, {0, 1, 0}};
  s.indices = {0, 1, 2};
  LeafTriangle tri = MakeLeafTriangle(s, 0);
  float t, u, v;
  RayPrecomp r(Ray{{0.25f, 0.5f, -1}, 0, {0, 0, 1}, 1});
  ASSERT_TRUE(IntersectTriangle(tri, r, 1.0f, &t, &u, &v));  // t == tmax counts
  EXPECT_EQ(t, 1.0f);
  EXPECT_FLOAT_EQ(u, 0.25f);
  EXPECT_FLOAT_EQ(v, 0.5f);
  EXPECT_FALSE(IntersectTriangle(tri, r, 0.99f, &t, &u, &v));
  RayPrecomp parallel(Ray{{0.25f, 0.25f, 0}, 0, {1, 0, 0}, kInf});  // in the plane: no hit, no NaN
  EXPECT_FALSE(IntersectTriangle(tri, parallel, kInf, &t, &u, &v));
}

}  // namespace
}  // namespace srdh
