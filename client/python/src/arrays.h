// srdh._native's array checks, shared by its sources (native.cc: the tracers; wire.cc: the
// service path's packing): an array is taken as the caller holds it (numpy, Dr.Jit through
// DLPack, the buffer protocol; on the CPU), its dtype and contiguity checked, never copied.
#pragma once

#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>

#include <cstdint>
#include <stdexcept>
#include <string>

#include "absl/strings/str_cat.h"

namespace srdh {

namespace nb = nanobind;

using In = nb::ndarray<nb::ro, nb::device::cpu>;
using Out = nb::ndarray<nb::device::cpu>;

inline std::string DtypeName(nb::dlpack::dtype d) {
  const char* code = "?";
  switch (static_cast<nb::dlpack::dtype_code>(d.code)) {
    case nb::dlpack::dtype_code::Int: code = "int"; break;
    case nb::dlpack::dtype_code::UInt: code = "uint"; break;
    case nb::dlpack::dtype_code::Float: code = "float"; break;
    case nb::dlpack::dtype_code::Bool: return "bool";
    default: code = "other"; break;
  }
  return absl::StrCat(code, d.bits);
}

enum class Kind { kFloat32, kUint32, kByte };  // kByte: uint8 or bool

inline bool Matches(nb::dlpack::dtype d, Kind k) {
  using C = nb::dlpack::dtype_code;
  if (d.lanes != 1) return false;
  switch (k) {
    case Kind::kFloat32: return d.code == uint8_t(C::Float) && d.bits == 32;
    case Kind::kUint32: return d.code == uint8_t(C::UInt) && d.bits == 32;
    case Kind::kByte: return (d.code == uint8_t(C::UInt) || d.code == uint8_t(C::Bool)) && d.bits == 8;
  }
  return false;
}

inline const char* Wanted(Kind k) {
  switch (k) {
    case Kind::kFloat32: return "float32";
    case Kind::kUint32: return "uint32";
    case Kind::kByte: return "uint8 or bool";
  }
  return "";
}

/// `a`'s element count, after checking its dtype and that its elements are C-contiguous.
/// `ndim` 0: any number of dimensions; `inner` non-zero: the last dimension must be that.
template <class A>
size_t Checked(const A& a, const char* name, Kind k, size_t ndim = 1, size_t inner = 0) {
  if (!Matches(a.dtype(), k))
    throw std::invalid_argument(absl::StrCat(name, ": a ", DtypeName(a.dtype()), " array; srdh reads the caller's memory without copying, "
                                             "so it must be ", Wanted(k), " (convert it first, e.g. numpy.asarray(x, numpy.",
                                             k == Kind::kByte ? "uint8" : Wanted(k), "))"));
  if (ndim && a.ndim() != ndim)
    throw std::invalid_argument(absl::StrCat(name, ": ", a.ndim(), " dimensions, not ", ndim));
  if (inner && (a.ndim() < 1 || a.shape(a.ndim() - 1) != inner))
    throw std::invalid_argument(absl::StrCat(name, ": the last dimension is ", a.ndim() ? a.shape(a.ndim() - 1) : 0, ", not ", inner));
  size_t count = 1;
  for (size_t i = 0; i < a.ndim(); ++i) count *= a.shape(i);
  int64_t want = 1;
  for (size_t i = a.ndim(); i-- > 0;) {
    if (a.shape(i) > 1 && a.stride(i) != want)
      throw std::invalid_argument(absl::StrCat(name, ": not contiguous (dimension ", i, " has a stride of ", a.stride(i), " elements, not ", want,
                                               "); srdh reads the caller's memory without copying: pass a contiguous array "
                                               "(numpy.ascontiguousarray, or one column per component)"));
    want *= static_cast<int64_t>(a.shape(i));
  }
  return count;
}


/// The service path's wire helpers (wire.cc): count_active, mark_sendable, pack_rays, request_bytes, unpack_answers,
/// batch_bounds.
void BindWire(nb::module_& m);

}  // namespace srdh
