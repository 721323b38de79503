// srdh._native's wire helpers for the service path (srdh/client.py, Client.occluded_columns):
// ray columns packed straight into the wire's 32-byte records (docs/design.md, "Wire and file
// formats") where they are sent from, either a shared-memory region or the bytes of an
// OccludedRequest, and answer bits spread back into the caller's one-byte-per-ray array.
//
// Only the active lanes are packed, in order; the columns are read where they lie (numpy, or
// Dr.Jit through DLPack after dr.eval), float32 and contiguous, or refused with a ValueError
// naming the argument. The packed rays are checked by the server's rules (ValidateRays), and a
// bad one is a ValueError naming its lane, before anything is sent; or, marked first by
// mark_sendable (the same rules), the lanes the server would refuse are left out. The GIL is
// released while the rays are read and written.
#include <Python.h>
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/optional.h>
#include <nanobind/stl/vector.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <optional>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

#if defined(__SSE2__)
#include <immintrin.h>
#endif

#include "absl/strings/str_cat.h"
#include "arrays.h"
#include "core/rays/ray_check.h"
#include "core/rays/ray_io.h"

namespace srdh {
namespace {

using namespace nb::literals;

/// The columns of a batch, checked: every one float32, contiguous and of one length.
struct Columns {
  const float* c[8] = {};  // ox oy oz tmin dx dy dz tmax (tmin may be null: 0)
  const uint8_t* active = nullptr;
  size_t n = 0;
};

Columns ColumnsOf(const In& ox, const In& oy, const In& oz, const In& dx, const In& dy, const In& dz, const std::optional<In>& tmin,
                  const In& tmax, const std::optional<In>& active) {
  Columns c;
  const std::pair<const In*, const char*> cols[8] = {{&ox, "org x"}, {&oy, "org y"}, {&oz, "org z"}, {tmin ? &*tmin : nullptr, "tmin"},
                                                     {&dx, "dir x"}, {&dy, "dir y"}, {&dz, "dir z"}, {&tmax, "maxt"}};
  c.n = Checked(ox, "org x", Kind::kFloat32);
  for (int k = 0; k < 8; ++k) {
    if (!cols[k].first) continue;
    size_t m = Checked(*cols[k].first, cols[k].second, Kind::kFloat32);
    if (m != c.n) throw std::invalid_argument(absl::StrCat(cols[k].second, ": ", m, " elements, org x has ", c.n));
    c.c[k] = static_cast<const float*>(cols[k].first->data());
  }
  if (active) {
    size_t m = Checked(*active, "active", Kind::kByte);
    if (m != c.n) throw std::invalid_argument(absl::StrCat("active: ", m, " elements, org x has ", c.n));
    c.active = static_cast<const uint8_t*>(active->data());
  }
  return c;
}

/// The lanes [begin, end) of `n`, checked (end -1: n).
std::pair<size_t, size_t> Range(int64_t begin, int64_t end, size_t n) {
  size_t e = end < 0 ? n : static_cast<size_t>(end);
  if (begin < 0 || static_cast<size_t>(begin) > e || e > n)
    throw std::invalid_argument(absl::StrCat("lanes [", begin, ", ", end, "): not within the ", n, " lanes"));
  return {static_cast<size_t>(begin), e};
}

/// `c` narrowed to its lanes [begin, end).
Columns Narrowed(Columns c, std::pair<size_t, size_t> lanes) {
  for (const float*& col : c.c)
    if (col) col += lanes.first;
  if (c.active) c.active += lanes.first;
  c.n = lanes.second - lanes.first;
  return c;
}

size_t CountActive(const uint8_t* active, size_t n) {
  if (!active) return n;
  size_t m = 0;
  for (size_t i = 0; i < n; ++i) m += active[i] != 0;
  return m;
}

/// Whether the server takes the ray (RayPassesChecks, ValidateRays' rule; a ray this refuses is
/// checked again by ValidateRays itself, which names the fault).
inline bool Sendable(const float r[8]) {
  Ray ray;
  std::memcpy(&ray, r, sizeof(Ray));
  return RayPassesChecks(ray);
}

template <bool kTmin>
inline void RayAt(const Columns& c, size_t i, float r[8]) {
  r[0] = c.c[0][i], r[1] = c.c[1][i], r[2] = c.c[2][i], r[3] = kTmin ? c.c[3][i] : 0.0f;
  r[4] = c.c[4][i], r[5] = c.c[5][i], r[6] = c.c[6][i], r[7] = c.c[7][i];
}

/// The active lanes of [lo, hi) checked: the first whose ray the server would refuse, with why
/// (ValidateRays' message), or hi. Branch-free over the block first (the common case: all good).
template <bool kTmin, bool kActive>
size_t FirstBad(const Columns& c, size_t lo, size_t hi, absl::Status* why) {
  unsigned all = 1;
  for (size_t i = lo; i < hi; ++i) {
    float r[8];
    RayAt<kTmin>(c, i, r);
    unsigned good = Sendable(r);
    if constexpr (kActive) good |= c.active[i] == 0;
    all &= good;
  }
  if (all) return hi;
  for (size_t i = lo; i < hi; ++i) {
    if (kActive && !c.active[i]) continue;
    Ray one;
    RayAt<kTmin>(c, i, reinterpret_cast<float*>(&one));
    if (absl::Status s = ValidateRays({&one, 1}); !s.ok()) {
      *why = s;
      return i;
    }
  }
  return hi;
}

/// The active lanes of [lo, hi) written to `dest` from record j on: the next j, or m + 1 if
/// they would pass m (the mask was changed since it was counted, by another thread). Four rays
/// at a time where SSE is there: eight column loads, two 4x4 transposes, two stores a ray.
template <bool kTmin, bool kActive>
size_t PackBlock(const Columns& c, size_t lo, size_t hi, char* dest, size_t j, size_t m) {
  size_t i = lo;
#if defined(__SSE2__)
  for (; i + 4 <= hi; i += 4) {
    __m128 a0 = _mm_loadu_ps(c.c[0] + i), a1 = _mm_loadu_ps(c.c[1] + i), a2 = _mm_loadu_ps(c.c[2] + i);
    __m128 a3 = kTmin ? _mm_loadu_ps(c.c[3] + i) : _mm_setzero_ps();
    __m128 b0 = _mm_loadu_ps(c.c[4] + i), b1 = _mm_loadu_ps(c.c[5] + i), b2 = _mm_loadu_ps(c.c[6] + i), b3 = _mm_loadu_ps(c.c[7] + i);
    _MM_TRANSPOSE4_PS(a0, a1, a2, a3);  // a_k: ox oy oz tmin of ray i + k
    _MM_TRANSPOSE4_PS(b0, b1, b2, b3);  // b_k: dx dy dz tmax
    auto put = [&](size_t k, __m128 o, __m128 d) {
      if (kActive && !c.active[i + k]) return true;
      if (j == m) return false;
      _mm_storeu_ps(reinterpret_cast<float*>(dest + j * sizeof(Ray)), o);
      _mm_storeu_ps(reinterpret_cast<float*>(dest + j * sizeof(Ray) + 16), d);
      ++j;
      return true;
    };
    if (!(put(0, a0, b0) && put(1, a1, b1) && put(2, a2, b2) && put(3, a3, b3))) return m + 1;
  }
#endif
  for (; i < hi; ++i) {
    if (kActive && !c.active[i]) continue;
    if (j == m) return m + 1;
    float r[8];
    RayAt<kTmin>(c, i, r);
    std::memcpy(dest + j++ * sizeof(Ray), r, sizeof(Ray));
  }
  return j;
}

/// The active lanes' rays written to `dest` (room for all m of them, any alignment) and
/// checked, a block at a time (checked while in cache, then packed): the lane of the first ray
/// the server would refuse, with why, or n. Stops early, also if the mask marks other than m
/// lanes (it was changed meanwhile, by another thread).
template <bool kTmin, bool kActive>
size_t PackLanes(const Columns& c, size_t m, char* dest, absl::Status* why) {
  constexpr size_t kBlock = 1024;
  const absl::Status changed = absl::FailedPreconditionError("active: changed while the rays were packed");
  size_t j = 0;
  for (size_t lo = 0; lo < c.n; lo += kBlock) {
    const size_t hi = std::min(c.n, lo + kBlock);
    if (size_t bad = FirstBad<kTmin, kActive>(c, lo, hi, why); bad != hi) return bad;
    if ((j = PackBlock<kTmin, kActive>(c, lo, hi, dest, j, m)) > m) return *why = changed, hi;
  }
  if (j != m) *why = changed;
  return c.n;
}

/// Writes the active rays to `dest` (PackLanes, without the GIL); a bad ray is a ValueError
/// naming its lane ("ray LANE: ...", counted from `first_lane`, the columns' first), and then
/// nothing is sent.
void Pack(const Columns& c, size_t m, char* dest, size_t first_lane) {
  absl::Status s;
  size_t lane;
  {
    nb::gil_scoped_release release;
    const bool tmin = c.c[3] != nullptr, active = c.active != nullptr;
    lane = tmin ? (active ? PackLanes<true, true>(c, m, dest, &s) : PackLanes<true, false>(c, m, dest, &s))
                : (active ? PackLanes<false, true>(c, m, dest, &s) : PackLanes<false, false>(c, m, dest, &s));
  }
  if (s.ok()) return;
  if (s.code() != absl::StatusCode::kInvalidArgument) throw std::runtime_error(std::string(s.message()));
  std::string msg(s.message());  // "ray 0: why (...)": the one ray checked
  size_t colon = msg.find(':');
  throw std::invalid_argument(absl::StrCat("ray ", first_lane + lane, colon == std::string::npos ? ": " + msg : msg.substr(colon)));
}

size_t VarintBytes(uint64_t v) {
  size_t k = 1;
  while (v >= 0x80) v >>= 7, ++k;
  return k;
}

char* PutVarint(char* p, uint64_t v) {
  while (v >= 0x80) *p++ = static_cast<char>((v & 0x7F) | 0x80), v >>= 7;
  *p++ = static_cast<char>(v);
  return p;
}

/// out[i] = 1 where lane i is active and its ray is one the server takes (Sendable), else 0;
/// the number marked.
template <bool kTmin, bool kActive>
size_t MarkLanes(const Columns& c, uint8_t* out) {
  size_t m = 0;
  for (size_t i = 0; i < c.n; ++i) {
    float r[8];
    RayAt<kTmin>(c, i, r);
    uint8_t s = Sendable(r);
    if constexpr (kActive) s &= c.active[i] != 0;
    out[i] = s;
    m += s;
  }
  return m;
}

size_t MarkSendable(const In& ox, const In& oy, const In& oz, const In& dx, const In& dy, const In& dz, const std::optional<In>& tmin,
                    const In& tmax, const std::optional<In>& active, const Out& out) {
  Columns c = ColumnsOf(ox, oy, oz, dx, dy, dz, tmin, tmax, active);
  if (Checked(out, "out", Kind::kByte) != c.n)
    throw std::invalid_argument(absl::StrCat("out: ", Checked(out, "out", Kind::kByte), " elements for ", c.n, " rays"));
  uint8_t* o = static_cast<uint8_t*>(out.data());
  nb::gil_scoped_release release;
  const bool t = c.c[3] != nullptr, a = c.active != nullptr;
  return t ? (a ? MarkLanes<true, true>(c, o) : MarkLanes<true, false>(c, o)) : (a ? MarkLanes<false, true>(c, o) : MarkLanes<false, false>(c, o));
}

size_t CountActiveOf(const std::optional<In>& active, size_t n, const std::optional<Out>& out) {
  if (out && Checked(*out, "out", Kind::kByte) != n)
    throw std::invalid_argument(absl::StrCat("out: ", Checked(*out, "out", Kind::kByte), " elements for ", n, " rays"));
  if (!active) return n;
  size_t k = Checked(*active, "active", Kind::kByte);
  if (k != n) throw std::invalid_argument(absl::StrCat("active: ", k, " elements for ", n, " rays"));
  return CountActive(static_cast<const uint8_t*>(active->data()), n);
}

size_t PackRays(const In& ox, const In& oy, const In& oz, const In& dx, const In& dy, const In& dz, const std::optional<In>& tmin,
                const In& tmax, const std::optional<In>& active, const Out& dest, uint64_t offset, int64_t begin, int64_t end) {
  Columns all = ColumnsOf(ox, oy, oz, dx, dy, dz, tmin, tmax, active);
  auto lanes = Range(begin, end, all.n);
  Columns c = Narrowed(all, lanes);
  size_t m = CountActive(c.active, c.n);
  size_t room = Checked(dest, "dest", Kind::kByte);
  if (offset > room || (room - offset) / sizeof(Ray) < m)
    throw std::invalid_argument(absl::StrCat("dest: ", m, " rays take ", m * sizeof(Ray), " bytes at byte ", offset, "; it has ", room));
  Pack(c, m, static_cast<char*>(dest.data()) + offset, lanes.first);
  return m;
}

nb::tuple RequestBytes(nb::bytes prefix, const In& ox, const In& oy, const In& oz, const In& dx, const In& dy, const In& dz,
                       const std::optional<In>& tmin, const In& tmax, const std::optional<In>& active, int64_t begin, int64_t end) {
  Columns all = ColumnsOf(ox, oy, oz, dx, dy, dz, tmin, tmax, active);
  auto lanes = Range(begin, end, all.n);
  Columns c = Narrowed(all, lanes);
  size_t m = CountActive(c.active, c.n);
  const uint64_t data = m * sizeof(Ray);
  const size_t head = prefix.size() + 1 + VarintBytes(data);
  // The message is made once, in its final bytes object: the fields before the rays as
  // protobuf serialized them, then `rays` (field 2, length-delimited), packed in place.
  // A message's fields may come in any order.
  PyObject* raw = PyBytes_FromStringAndSize(nullptr, static_cast<Py_ssize_t>(head + data));
  if (!raw) throw nb::python_error();
  nb::bytes out = nb::steal<nb::bytes>(raw);
  char* p = PyBytes_AS_STRING(raw);
  std::memcpy(p, prefix.c_str(), prefix.size());
  p[prefix.size()] = 0x12;
  char* rays = PutVarint(p + prefix.size() + 1, data);
  Pack(c, m, rays, lanes.first);
  return nb::make_tuple(out, m);
}

void UnpackAnswers(const In& bits, uint64_t offset, uint64_t count, const std::optional<In>& active, const Out& out, int64_t begin,
                   int64_t end) {
  size_t have = Checked(bits, "bits", Kind::kByte, 0);
  size_t all = Checked(out, "out", Kind::kByte);
  auto lanes = Range(begin, end, all);
  const size_t n = lanes.second - lanes.first;
  const uint8_t* a = nullptr;
  if (active) {
    if (Checked(*active, "active", Kind::kByte) != all) throw std::invalid_argument("active: not one element per element of out");
    a = static_cast<const uint8_t*>(active->data()) + lanes.first;
  }
  if (CountActive(a, n) != count) throw std::invalid_argument(absl::StrCat("answers: ", count, " for ", CountActive(a, n), " active lanes"));
  if (offset > have || have - offset < (count + 7) / 8)
    throw std::invalid_argument(absl::StrCat("bits: ", count, " answers need ", (count + 7) / 8, " bytes at byte ", offset, "; it has ", have));
  const uint8_t* b = static_cast<const uint8_t*>(bits.data()) + offset;
  uint8_t* o = static_cast<uint8_t*>(out.data()) + lanes.first;
  nb::gil_scoped_release release;
  size_t j = 0;
  for (size_t i = 0; i < n; ++i) {
    if (a && !a[i]) {
      o[i] = 0;
      continue;
    }
    o[i] = j < count ? (b[j >> 3] >> (j & 7)) & 1 : 0;  // j < count unless the mask changed meanwhile
    ++j;
  }
}

/// The lanes where each batch of `batch` active lanes starts, then n: [0, ..., n].
std::vector<size_t> BatchBounds(const std::optional<In>& active, size_t n, uint64_t batch) {
  if (batch == 0) throw std::invalid_argument("batch: 0");
  const uint8_t* a = nullptr;
  if (active) {
    if (Checked(*active, "active", Kind::kByte) != n) throw std::invalid_argument(absl::StrCat("active: not ", n, " elements"));
    a = static_cast<const uint8_t*>(active->data());
  }
  std::vector<size_t> bounds{0};
  uint64_t k = 0;
  for (size_t i = 0; i < n; ++i) {
    if (a && !a[i]) continue;
    if (k++ == batch) {
      bounds.push_back(i);
      k = 1;
    }
  }
  bounds.push_back(n);
  return bounds;
}

}  // namespace

void BindWire(nb::module_& m) {
  m.def("count_active", &CountActiveOf, "active"_a.noconvert().none(), "n"_a, "out"_a.noconvert().none() = nb::none(),
        "The number of lanes `active` (uint8 or bool, or None: all n) marks; `out`, if given, checked to hold n answers.");
  m.def("mark_sendable", &MarkSendable, "ox"_a.noconvert(), "oy"_a.noconvert(), "oz"_a.noconvert(), "dx"_a.noconvert(),
        "dy"_a.noconvert(), "dz"_a.noconvert(), "tmin"_a.noconvert().none(), "tmax"_a.noconvert(), "active"_a.noconvert().none(),
        "out"_a.noconvert(),
        "Writes out[i] (uint8 or bool) = whether lane i is active and its ray one the server takes; returns how many are.");
  m.def("pack_rays", &PackRays, "ox"_a.noconvert(), "oy"_a.noconvert(), "oz"_a.noconvert(), "dx"_a.noconvert(), "dy"_a.noconvert(),
        "dz"_a.noconvert(), "tmin"_a.noconvert().none(), "tmax"_a.noconvert(), "active"_a.noconvert().none(), "dest"_a.noconvert(), "offset"_a,
        "begin"_a = 0, "end"_a = -1,
        "Packs the rays of the active lanes in [begin, end) (end -1: all) as 32-byte records at byte `offset` of `dest` (a writable "
        "uint8 array); returns their number.");
  m.def("request_bytes", &RequestBytes, "prefix"_a, "ox"_a.noconvert(), "oy"_a.noconvert(), "oz"_a.noconvert(), "dx"_a.noconvert(),
        "dy"_a.noconvert(), "dz"_a.noconvert(), "tmin"_a.noconvert().none(), "tmax"_a.noconvert(), "active"_a.noconvert().none(),
        "begin"_a = 0, "end"_a = -1,
        "(message, count): the serialized OccludedRequest `prefix` (no rays) with the rays of the active lanes in [begin, end) as "
        "its `rays` field.");
  m.def("unpack_answers", &UnpackAnswers, "bits"_a.noconvert(), "offset"_a, "count"_a, "active"_a.noconvert().none(), "out"_a.noconvert(),
        "begin"_a = 0, "end"_a = -1,
        "Writes out[i] (uint8 or bool) for i in [begin, end) = the next of `count` answer bits (least significant first, from "
        "byte `offset` of `bits`) for each active lane, 0 for the others.");
  m.def("batch_bounds", &BatchBounds, "active"_a.noconvert().none(), "n"_a, "batch"_a,
        "The lanes where each batch of `batch` active lanes starts, then n: batch b is the lanes [bounds[b], bounds[b + 1]).");
}

}  // namespace srdh
