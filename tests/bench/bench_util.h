// Order statistics the benchmarks report (machines are noisy: quote medians).
#pragma once

#include <algorithm>
#include <vector>

namespace srdh::bench {

/// The q-quantile (0..1) of `v`, nearest rank; 0 for an empty set.
inline double Quantile(std::vector<double> v, double q) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  return v[std::min(v.size() - 1, static_cast<size_t>(q * v.size()))];
}

inline double Median(const std::vector<double>& v) { return Quantile(v, 0.5); }

}  // namespace srdh::bench
