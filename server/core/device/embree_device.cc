#include "core/device/embree_device.h"

#include <pmmintrin.h>
#include <xmmintrin.h>

#include <mutex>
#include <string>

#include "absl/strings/str_cat.h"

namespace srdh {
namespace {

thread_local std::string last_error;

void OnEmbreeError(void*, RTCError code, const char* message) {
  last_error = absl::StrCat("embree error ", static_cast<int>(code), ": ", message ? message : "");
}

}  // namespace

absl::StatusOr<RTCDevice> SharedEmbreeDevice() {
  static std::once_flag once;
  static RTCDevice device = nullptr;
  static std::string error;
  std::call_once(once, [] {
    device = rtcNewDevice(nullptr);
    if (!device) {
      error = absl::StrCat("cannot create the Embree device (error ",
                           static_cast<int>(rtcGetDeviceError(nullptr)), ")");
      return;
    }
    rtcSetDeviceErrorFunction(device, OnEmbreeError, nullptr);
  });
  if (!device) return absl::InternalError(error);
  return device;
}

void ClearEmbreeError() { last_error.clear(); }

absl::Status TakeEmbreeError(const char* what) {
  if (last_error.empty()) return absl::OkStatus();
  absl::Status s = absl::InternalError(absl::StrCat(what, ": ", last_error));
  last_error.clear();
  return s;
}

FlushToZeroScope::FlushToZeroScope() : saved_(_mm_getcsr()) {
  _MM_SET_FLUSH_ZERO_MODE(_MM_FLUSH_ZERO_ON);
  _MM_SET_DENORMALS_ZERO_MODE(_MM_DENORMALS_ZERO_ON);
}

FlushToZeroScope::~FlushToZeroScope() { _mm_setcsr(saved_); }

DenormalsScope::DenormalsScope() : saved_(_mm_getcsr()) {
  _MM_SET_FLUSH_ZERO_MODE(_MM_FLUSH_ZERO_OFF);
  _MM_SET_DENORMALS_ZERO_MODE(_MM_DENORMALS_ZERO_OFF);
}

DenormalsScope::~DenormalsScope() { _mm_setcsr(saved_); }

}  // namespace srdh
