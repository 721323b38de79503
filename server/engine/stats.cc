#include "engine/stats.h"

#include <cmath>

namespace srdh::service {

int LatencyHistogram::Bucket(double micros) {
  if (!(micros >= 1.0)) return 0;
  int e;
  double m = std::frexp(micros, &e);  // micros = m * 2^e, m in [0.5, 1)
  int b = (e - 1) * kSub + static_cast<int>((m - 0.5) * 2 * kSub);
  return std::min(b, kSub * kOctaves - 1);
}

double LatencyHistogram::BucketMid(int b) {
  int octave = b / kSub, sub = b % kSub;
  return std::ldexp(1.0 + (sub + 0.5) / kSub, octave);
}

void LatencyHistogram::Record(double micros) { counts_[Bucket(micros)].fetch_add(1, std::memory_order_relaxed); }

uint64_t LatencyHistogram::Count() const {
  uint64_t total = 0;
  for (const auto& c : counts_) total += c.load(std::memory_order_relaxed);
  return total;
}

double LatencyHistogram::QuantileMs(double q) const {
  uint64_t total = Count();
  if (total == 0) return 0;
  uint64_t want = static_cast<uint64_t>(std::ceil(q * total)), seen = 0;
  for (int b = 0; b < kSub * kOctaves; ++b) {
    seen += counts_[b].load(std::memory_order_relaxed);
    if (seen >= want) return BucketMid(b) / 1000.0;
  }
  return BucketMid(kSub * kOctaves - 1) / 1000.0;
}

}  // namespace srdh::service
