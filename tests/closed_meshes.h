// Closed triangle meshes (no ray from inside may leave them) and rays aimed at their vertices,
// edges and faces: the leak test of tests/core/bvh/precision_test.cc and srdh-bench-precision.
#pragma once

#include <cmath>
#include <cstdio>
#include <map>
#include <random>
#include <string>
#include <tuple>
#include <vector>

#include "core/ray.h"
#include "core/scene/scene.h"

namespace srdh::testing {

struct Mesh {
  std::string name;
  std::vector<double> pos;  ///< xyz in double, before the float conversion
  std::vector<uint32_t> idx;
};

/// An icosahedron subdivided `levels` times onto the unit sphere: closed, shared vertices.
inline Mesh Icosphere(int levels) {
  const double t = (1 + std::sqrt(5.0)) / 2;
  Mesh m{"icosphere"};
  double v[12][3] = {{-1, t, 0}, {1, t, 0}, {-1, -t, 0}, {1, -t, 0}, {0, -1, t}, {0, 1, t},
                     {0, -1, -t}, {0, 1, -t}, {t, 0, -1}, {t, 0, 1}, {-t, 0, -1}, {-t, 0, 1}};
  for (auto& p : v) {
    double l = std::sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2]);
    for (double c : p) m.pos.push_back(c / l);
  }
  m.idx = {0, 11, 5, 0, 5, 1, 0, 1, 7, 0, 7, 10, 0, 10, 11, 1, 5, 9, 5, 11, 4, 11, 10, 2, 10, 7, 6, 7, 1, 8,
           3, 9, 4, 3, 4, 2, 3, 2, 6, 3, 6, 8, 3, 8, 9, 4, 9, 5, 2, 4, 11, 6, 2, 10, 8, 6, 7, 9, 8, 1};
  for (int l = 0; l < levels; ++l) {
    std::map<std::pair<uint32_t, uint32_t>, uint32_t> mid;
    auto middle = [&](uint32_t a, uint32_t b) {
      auto key = std::minmax(a, b);
      auto it = mid.find(key);
      if (it != mid.end()) return it->second;
      double p[3], len = 0;
      for (int c = 0; c < 3; ++c) p[c] = (m.pos[3 * a + c] + m.pos[3 * b + c]) / 2, len += p[c] * p[c];
      for (double& c : p) m.pos.push_back(c / std::sqrt(len));
      uint32_t i = static_cast<uint32_t>(m.pos.size() / 3 - 1);
      mid[key] = i;
      return i;
    };
    std::vector<uint32_t> next;
    for (size_t f = 0; f < m.idx.size(); f += 3) {
      uint32_t a = m.idx[f], b = m.idx[f + 1], c = m.idx[f + 2];
      uint32_t ab = middle(a, b), bc = middle(b, c), ca = middle(c, a);
      next.insert(next.end(), {a, ab, ca, b, bc, ab, c, ca, bc, ab, bc, ca});
    }
    m.idx = std::move(next);
  }
  return m;
}

/// A cube [-1, 1]^3 whose faces are n x n grids of quads, two triangles each, vertices shared.
inline Mesh TiledCube(int n) {
  Mesh m{"tiled-cube"};
  std::map<std::tuple<int, int, int>, uint32_t> vid;
  auto vertex = [&](int x, int y, int z) {  // grid coordinates 0..n
    auto key = std::make_tuple(x, y, z);
    auto it = vid.find(key);
    if (it != vid.end()) return it->second;
    m.pos.insert(m.pos.end(), {2.0 * x / n - 1, 2.0 * y / n - 1, 2.0 * z / n - 1});
    uint32_t i = static_cast<uint32_t>(m.pos.size() / 3 - 1);
    vid[key] = i;
    return i;
  };
  for (int axis = 0; axis < 3; ++axis)
    for (int side = 0; side <= n; side += n)
      for (int i = 0; i < n; ++i)
        for (int j = 0; j < n; ++j) {
          auto at = [&](int a, int b) {
            int c[3];
            c[axis] = side, c[(axis + 1) % 3] = a, c[(axis + 2) % 3] = b;
            return vertex(c[0], c[1], c[2]);
          };
          uint32_t p00 = at(i, j), p10 = at(i + 1, j), p01 = at(i, j + 1), p11 = at(i + 1, j + 1);
          m.idx.insert(m.idx.end(), {p00, p10, p11, p00, p11, p01});
        }
  return m;
}

inline Scene Place(const Mesh& m, double scale, double offset) {
  Scene s;
  s.source = m.name;
  for (size_t i = 0; i < m.pos.size(); i += 3)
    s.positions.push_back({static_cast<float>(m.pos[i] * scale + offset), static_cast<float>(m.pos[i + 1] * scale + offset),
                           static_cast<float>(m.pos[i + 2] * scale + offset)});
  s.indices = m.idx;
  return s;
}

/// Writes `s` as an OBJ file (vertices at 9 significant digits, which round-trip float).
inline std::string ObjText(const Scene& s) {
  std::string obj;
  char line[96];
  for (const Vec3& v : s.positions) obj += (std::snprintf(line, sizeof line, "v %.9g %.9g %.9g\n", v.x, v.y, v.z), line);
  for (size_t f = 0; f < s.indices.size(); f += 3)
    obj += (std::snprintf(line, sizeof line, "f %u %u %u\n", s.indices[f] + 1, s.indices[f + 1] + 1, s.indices[f + 2] + 1), line);
  return obj;
}

/// Rays from inside the mesh aimed exactly at its (float) vertices, at points on its edges
/// (midpoints and random ones) and at random points of its triangles, each with tmax = 2:
/// twice as far as its target, so every one of them must be occluded.
inline std::vector<Ray> RaysFromInside(const Scene& s, double scale, double offset, uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> uni(0, 1);
  std::vector<Ray> rays;
  auto aim = [&](Vec3 org, Vec3 target) {
    Vec3 d = target - org;
    if (d.x == 0 && d.y == 0 && d.z == 0) return;
    rays.push_back({org, 0.0f, d, 2.0f});
  };
  std::vector<Vec3> origins = {{static_cast<float>(offset), static_cast<float>(offset), static_cast<float>(offset)}};
  for (int k = 0; k < 3; ++k)
    origins.push_back({static_cast<float>(offset + scale * (uni(rng) - 0.5) * 0.6), static_cast<float>(offset + scale * (uni(rng) - 0.5) * 0.6),
                       static_cast<float>(offset + scale * (uni(rng) - 0.5) * 0.6)});
  for (const Vec3& o : origins) {
    for (const Vec3& v : s.positions) aim(o, v);
    for (size_t f = 0; f < s.indices.size(); f += 3)
      for (int e = 0; e < 3; ++e) {
        Vec3 a = s.positions[s.indices[f + e]], b = s.positions[s.indices[f + (e + 1) % 3]];
        float w = e == 0 ? 0.5f : static_cast<float>(uni(rng));
        aim(o, a + w * (b - a));
      }
    for (int k = 0; k < 500; ++k) {
      size_t f = 3 * (rng() % (s.indices.size() / 3));
      double u = uni(rng), v = uni(rng);
      if (u + v > 1) u = 1 - u, v = 1 - v;
      Vec3 a = s.positions[s.indices[f]], b = s.positions[s.indices[f + 1]], c = s.positions[s.indices[f + 2]];
      aim(o, a + static_cast<float>(u) * (b - a) + static_cast<float>(v) * (c - a));
    }
  }
  return rays;
}

/// The (scale, offset) placements of the leak test: scales 1e-6..1e6, offsets 0..1e7 where
/// the mesh stays representable in float (its size at least 1e-4 of its offset).
struct Placement {
  double scale, offset;
};
inline std::vector<Placement> LeakPlacements() {
  std::vector<Placement> out;
  for (double scale : {1e-6, 1e-3, 1.0, 1e3, 1e6})
    for (double offset : {0.0, 1e3, 1e5, 1e7})
      if (offset == 0 || scale >= offset * 1e-4) out.push_back({scale, offset});
  return out;
}

}  // namespace srdh::testing
