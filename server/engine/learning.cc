#include "engine/learning.h"

#include <cmath>

namespace srdh::service {
namespace {

bool MayWrite(Role role) { return static_cast<int>(role) >= static_cast<int>(Role::kWrite); }

}  // namespace

SampleShare LearningPolicy::Share(double asked, Role role) const {
  SampleShare s;
  s.asked = asked > 0 ? asked : options_.sample_traffic;
  s.clamped = !MayWrite(role) && s.asked > options_.sample_traffic;
  s.applied = s.clamped ? options_.sample_traffic : s.asked;
  return s;
}

uint64_t LearningPolicy::ReportedKept(uint64_t sampled, uint64_t answered, Role role) const {
  if (MayWrite(role)) return sampled;
  double allowed = std::ceil(options_.sample_traffic * static_cast<double>(answered));
  return static_cast<double>(sampled) > allowed ? static_cast<uint64_t>(allowed) : sampled;
}

}  // namespace srdh::service
