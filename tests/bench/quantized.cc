#include "quantized.h"

#include <algorithm>
#include <cmath>
#include <cstring>

#include "absl/strings/str_cat.h"

namespace srdh::bench {
namespace {

/// origin + q * scale as the kernel computes it (float, no contraction).
float Decode(float origin, float scale, int q) {
  volatile float product = static_cast<float>(q) * scale;  // exact: q < 2^8, scale a power of two
  return origin + product;
}

}  // namespace

absl::StatusOr<QuantizedWide8> Quantize(const Wide8Bvh& wide) {
  QuantizedWide8 out;
  out.packs = wide.packs;
  out.nodes.resize(wide.nodes.size());
  for (size_t i = 0; i < wide.nodes.size(); ++i) {
    const WideNode<8>& n = wide.nodes[i];
    QuantizedNode8& q = out.nodes[i];
    std::memset(&q, 0, sizeof q);
    q.count = n.count;
    std::memcpy(q.child, n.child, sizeof q.child);
    std::memcpy(q.orders, n.orders, sizeof q.orders);
    for (int a = 0; a < 3; ++a) {
      float lo = INFINITY, hi = -INFINITY;
      for (int c = 0; c < 8; ++c)
        if (n.bounds[a][c] <= n.bounds[3 + a][c]) lo = std::min(lo, n.bounds[a][c]), hi = std::max(hi, n.bounds[3 + a][c]);
      if (!(lo <= hi)) lo = hi = 0;  // no child in use
      q.origin[a] = lo;
      // The smallest power of two whose 255 steps reach past `hi` once decoded.
      int e = hi > lo ? std::ilogb((double{hi} - lo) / 255.0) : -126;
      for (;; ++e) {
        float s = std::ldexp(1.0f, std::max(e, -126));
        if (Decode(lo, s, 255) >= hi) {
          q.exponent[a] = static_cast<int8_t>(std::max(e, -126));
          break;
        }
        if (e > 127) return absl::InternalError(absl::StrCat("node ", i, ": box too large to quantize"));
      }
      const float s = std::ldexp(1.0f, q.exponent[a]);
      for (int c = 0; c < 8; ++c) {
        float cmin = n.bounds[a][c], cmax = n.bounds[3 + a][c];
        if (!(cmin <= cmax)) {  // an empty slot: min above max
          q.q[a][c] = 255;
          q.q[3 + a][c] = 0;
          continue;
        }
        int qmin = std::clamp(static_cast<int>(std::floor((double{cmin} - lo) / s)), 0, 255);
        int qmax = std::clamp(static_cast<int>(std::ceil((double{cmax} - lo) / s)), 0, 255);
        while (qmin > 0 && Decode(lo, s, qmin) > cmin) --qmin;
        while (qmax < 255 && Decode(lo, s, qmax) < cmax) ++qmax;
        if (Decode(lo, s, qmin) > cmin || Decode(lo, s, qmax) < cmax)
          return absl::InternalError(absl::StrCat("node ", i, " child ", c, ": the quantized box does not contain the float box"));
        q.q[a][c] = static_cast<uint8_t>(qmin);
        q.q[3 + a][c] = static_cast<uint8_t>(qmax);
      }
    }
  }
  return out;
}

}  // namespace srdh::bench
