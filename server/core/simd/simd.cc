#include "core/simd/simd.h"

#include <atomic>
#include <cstdlib>

#include "absl/strings/str_cat.h"

namespace srdh {
namespace {

std::atomic<int> forced{-1};

SimdPath Best() {
  SimdPath best = SimdPath::kSse;
  for (SimdPath p : SupportedSimdPaths()) best = p;
  return best;
}

SimdPath DefaultPath() {
  static const SimdPath path = [] {
    if (const char* env = std::getenv("SRDH_SIMD"); env && *env && std::string_view(env) != "auto") {
      std::optional<SimdPath> p = ParseSimdPath(env);
      if (p && CpuSupports(*p)) return *p;
    }
    return Best();
  }();
  return path;
}

}  // namespace

std::string_view SimdPathName(SimdPath p) {
  switch (p) {
    case SimdPath::kSse: return "sse2";
    case SimdPath::kAvx2: return "avx2";
    case SimdPath::kAvx512: return "avx512";
  }
  return "?";
}

std::optional<SimdPath> ParseSimdPath(std::string_view s) {
  if (s == "sse2" || s == "sse") return SimdPath::kSse;
  if (s == "avx2") return SimdPath::kAvx2;
  if (s == "avx512" || s == "avx-512") return SimdPath::kAvx512;
  return std::nullopt;
}

bool CpuSupports(SimdPath p) {
  __builtin_cpu_init();
  switch (p) {
    case SimdPath::kSse: return true;  // every x86-64 CPU has SSE2
    case SimdPath::kAvx2:
      return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") && __builtin_cpu_supports("bmi2");
    case SimdPath::kAvx512:
      return CpuSupports(SimdPath::kAvx2) && __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512vl") &&
             __builtin_cpu_supports("avx512dq") && __builtin_cpu_supports("avx512bw");
  }
  return false;
}

std::vector<SimdPath> SupportedSimdPaths() {
  std::vector<SimdPath> out;
  for (SimdPath p : {SimdPath::kSse, SimdPath::kAvx2, SimdPath::kAvx512})
    if (CpuSupports(p)) out.push_back(p);
  return out;
}

SimdPath ActiveSimdPath() {
  int f = forced.load(std::memory_order_relaxed);
  return f >= 0 ? static_cast<SimdPath>(f) : DefaultPath();
}

absl::Status ForceSimdPath(SimdPath p) {
  if (!CpuSupports(p))
    return absl::FailedPreconditionError(absl::StrCat("this CPU has no ", std::string(SimdPathName(p)), " (", SimdSummary(), ")"));
  forced.store(static_cast<int>(p));
  return absl::OkStatus();
}

absl::Status ForceSimdPath(std::string_view name) {
  if (name == "auto") {
    forced.store(-1);
    return absl::OkStatus();
  }
  std::optional<SimdPath> p = ParseSimdPath(name);
  if (!p) return absl::InvalidArgumentError(absl::StrCat("unknown SIMD path '", std::string(name), "' (auto, sse2, avx2, avx512)"));
  return ForceSimdPath(*p);
}

std::string SimdSummary() {
  std::string supported;
  for (SimdPath p : SupportedSimdPaths()) absl::StrAppend(&supported, supported.empty() ? "" : " ", std::string(SimdPathName(p)));
  const char* env = std::getenv("SRDH_SIMD");
  std::string note;
  if (env && *env) {
    std::optional<SimdPath> p = ParseSimdPath(env);
    bool used = std::string_view(env) == "auto" || (p && CpuSupports(*p));
    note = absl::StrCat("; SRDH_SIMD=", env, used ? "" : p ? " ignored: this CPU lacks it" : " ignored: unknown (auto, sse2, avx2, avx512)");
  }
  return absl::StrCat("simd ", std::string(SimdPathName(ActiveSimdPath())), " (cpu supports: ", supported, note, ")");
}

const WideKernels& KernelsFor(SimdPath p) {
  switch (p) {
    case SimdPath::kAvx512: return simd_avx512::Kernels();
    case SimdPath::kAvx2: return simd_avx2::Kernels();
    default: return simd_sse::Kernels();
  }
}

}  // namespace srdh
