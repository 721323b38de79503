// srdh._native: srdh::LocalTracer (client/local_tracer.h) in Python's own process, with
// nanobind. The Python side is srdh/local.py (srdh.LocalTracer); this module only checks what
// it is given and calls the engine.
//
// Arrays are read where the caller keeps them: anything nanobind's nb::ndarray takes (numpy,
// Dr.Jit after dr.eval, or any object speaking DLPack or the buffer protocol) on the CPU. An
// array of another dtype, or one whose elements are not contiguous, is refused with a
// ValueError naming the argument, never copied behind the caller's back. Answers are written
// into the caller's own `out` (uint8 or bool, one byte per ray). The GIL is released while the
// engine traces, builds or waits. A non-OK absl::Status becomes a ValueError
// (INVALID_ARGUMENT, OUT_OF_RANGE: the message names the bad ray's index) or a RuntimeError.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/optional.h>
#include <nanobind/stl/string.h>

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <deque>
#include <mutex>
#include <vector>
#include <algorithm>
#include <cstdint>
#include <memory>
#include <optional>
#include <span>
#include <stdexcept>
#include <string>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"
#include "arrays.h"
#include "drjit_pool.h"
#include "client/local_tracer.h"
#include "engine/tree_bundle.h"

namespace nb = nanobind;
using namespace nb::literals;

namespace srdh {
namespace {

[[noreturn]] void Raise(const absl::Status& s) {
  std::string msg(s.message());
  if (s.code() == absl::StatusCode::kInvalidArgument || s.code() == absl::StatusCode::kOutOfRange) throw std::invalid_argument(msg);
  throw std::runtime_error(absl::StrCat(absl::StatusCodeToString(s.code()), ": ", msg));
}

void Check(const absl::Status& s) {
  if (!s.ok()) Raise(s);
}

template <class T>
std::span<const T> Span(const In& a, const char* name, Kind k) {
  size_t n = Checked(a, name, k);
  return {static_cast<const T*>(a.data()), n};
}

service::TreeId ParseTree(const std::string& s) {
  if (s == "auto") return service::TreeId::kAuto;
  if (s == "srdh") return service::TreeId::kSrdh;
  if (s == "sah") return service::TreeId::kSah;
  if (s == "embree") return service::TreeId::kEmbree;
  throw std::invalid_argument(absl::StrCat("tree: '", s, "' is not one of auto, srdh, sah, embree"));
}

std::optional<Precision> ParsePrecision(const std::optional<std::string>& s) {
  if (!s || *s == "default") return std::nullopt;
  if (*s == "fast") return Precision::kFast;
  if (*s == "robust") return Precision::kRobust;
  throw std::invalid_argument(absl::StrCat("precision: '", *s, "' is not one of fast, robust (or None: the tracer's)"));
}

std::optional<AlphaMode> ParseAlpha(const std::optional<std::string>& s) {
  if (!s || *s == "default") return std::nullopt;
  if (*s == "exact") return AlphaMode::kExact;
  if (*s == "opaque") return AlphaMode::kOpaque;
  throw std::invalid_argument(absl::StrCat("alpha: '", *s, "' is not one of exact, opaque"));
}

/// The answers' buffer: one byte per ray, the caller's, written in place.
uint8_t* OutBytes(const Out& out, size_t n) {
  size_t m = Checked(out, "out", Kind::kByte, 0);
  if (m != n) throw std::invalid_argument(absl::StrCat("out: ", m, " elements for ", n, " rays"));
  return static_cast<uint8_t*>(out.data());
}

uint32_t* StepsOut(const std::optional<Out>& steps, size_t n) {
  if (!steps) return nullptr;
  size_t m = Checked(*steps, "steps", Kind::kUint32, 0);
  if (m != n) throw std::invalid_argument(absl::StrCat("steps: ", m, " elements for ", n, " rays"));
  return static_cast<uint32_t*>(steps->data());
}

std::span<const Ray> RaysOf(const In& rays) {
  size_t count = Checked(rays, "rays", Kind::kFloat32, 2, 8);
  return {reinterpret_cast<const Ray*>(rays.data()), count / 8};
}

std::chrono::milliseconds Millis(double timeout_s) {
  if (!(timeout_s >= 0)) throw std::invalid_argument(absl::StrCat("timeout_s: ", timeout_s, " is not a non-negative number of seconds"));
  return std::chrono::milliseconds(static_cast<int64_t>(std::min(timeout_s, 1e9) * 1000.0));
}

nb::tuple InfoTuple(const LocalAnswerInfo& info) { return nb::make_tuple(info.tree, info.kind, info.version, info.traversal_steps); }

/// The queries, on the tracer set by the subclass (Tracer: an embedded one, made at once;
/// Attached: one over the server's trees, made by the first bundle).
class Engine {
 public:
  virtual ~Engine() = default;

  nb::tuple OccludedColumns(const In& ox, const In& oy, const In& oz, const In& dx, const In& dy, const In& dz, const std::optional<In>& tmin,
                            const In& tmax, const std::optional<In>& active, const Out& out, const std::optional<Out>& steps,
                            const std::string& tree, const std::optional<std::string>& precision, const std::optional<std::string>& alpha,
                            int threads, bool sample, bool skip_invalid) {
    RayColumns c;
    c.org_x = Span<float>(ox, "org x", Kind::kFloat32);
    c.org_y = Span<float>(oy, "org y", Kind::kFloat32);
    c.org_z = Span<float>(oz, "org z", Kind::kFloat32);
    c.dir_x = Span<float>(dx, "dir x", Kind::kFloat32);
    c.dir_y = Span<float>(dy, "dir y", Kind::kFloat32);
    c.dir_z = Span<float>(dz, "dir z", Kind::kFloat32);
    if (tmin) c.tmin = Span<float>(*tmin, "tmin", Kind::kFloat32);
    c.tmax = Span<float>(tmax, "maxt", Kind::kFloat32);
    if (active) c.active = Span<uint8_t>(*active, "active", Kind::kByte);
    const size_t n = c.org_x.size();
    uint8_t* o = OutBytes(out, n);
    LocalAnswerInfo info;
    LocalQuery q = Query(tree, precision, alpha, threads, sample, &info);
    q.skip_invalid = skip_invalid;
    q.steps_out = StepsOut(steps, n);
    LocalTracer* t = T();
    absl::Status s;
    {
      nb::gil_scoped_release release;
      s = t->Occluded(c, o, q);
    }
    calls_.fetch_add(1, std::memory_order_relaxed);
    Check(s);
    return InfoTuple(info);
  }

  nb::tuple OccludedRays(const In& rays, const Out& out, const std::optional<Out>& steps, const std::string& tree,
                         const std::optional<std::string>& precision, const std::optional<std::string>& alpha, int threads, bool sample, bool skip_invalid) {
    std::span<const Ray> r = RaysOf(rays);
    uint8_t* o = OutBytes(out, r.size());
    LocalAnswerInfo info;
    LocalQuery q = Query(tree, precision, alpha, threads, sample, &info);
    q.skip_invalid = skip_invalid;
    q.steps_out = StepsOut(steps, r.size());
    LocalTracer* t = T();
    absl::Status s;
    {
      nb::gil_scoped_release release;
      s = t->Occluded(r, o, q);
    }
    calls_.fetch_add(1, std::memory_order_relaxed);
    Check(s);
    return InfoTuple(info);
  }

  /// Closest hits into `hits` ((N, 4) float32: t, the triangle's bits as uint32, u, v).
  void Intersect(const In& rays, const Out& hits, int threads) {
    std::span<const Ray> r = RaysOf(rays);
    size_t m = Checked(hits, "hits", Kind::kFloat32, 2, 4);
    if (m / 4 != r.size()) throw std::invalid_argument(absl::StrCat("hits: ", m / 4, " rows for ", r.size(), " rays"));
    static_assert(sizeof(Hit) == 16);
    Hit* h = static_cast<Hit*>(hits.data());
    LocalTracer* t = T();
    absl::Status s;
    {
      nb::gil_scoped_release release;
      s = t->Intersect(r, h, threads);
    }
    Check(s);
  }

  void SubmitRays(const In& rays) {
    std::span<const Ray> r = RaysOf(rays);
    LocalTracer* t = T();
    absl::Status s;
    {
      nb::gil_scoped_release release;
      s = t->SubmitRays(r);
    }
    Check(s);
  }

  void Rebuild() { Check(T()->Rebuild()); }

  bool WaitForRebuild(double timeout_s) {
    LocalTracer* t = T();
    nb::gil_scoped_release release;
    return t->WaitForRebuild(Millis(timeout_s));
  }

  nb::dict Stats() const {
    return LocalStats(T()->Stats());
  }

  static nb::dict LocalStats(const LocalTracerStats& s) {
    nb::dict d;
    d["version"] = s.version;
    d["tree"] = s.tree;
    d["kind"] = s.kind;
    d["layout"] = s.layout;
    d["auto_reason"] = s.auto_reason;
    d["rays_answered"] = s.rays_answered;
    d["rays_sampled"] = s.rays_sampled;
    d["reservoir_rays"] = s.reservoir_rays;
    d["fresh_rays"] = s.fresh_rays;
    d["rebuilds_done"] = s.rebuilds_done;
    d["rebuilds_failed"] = s.rebuilds_failed;
    d["last_error"] = s.last_error;
    d["last_build_ms"] = s.last_build_ms;
    d["last_all_hits_ms"] = s.last_all_hits_ms;
    d["last_predicted_step_reduction"] = s.last_predicted_step_reduction;
    d["rebuilding"] = s.rebuilding;
    d["bytes_held"] = s.bytes_held;
    return d;
  }

  uint64_t Version() const { return T()->Snapshot()->version; }
  /// Calls answered (occluded), for an attached tracer's reports.
  uint64_t Calls() const { return calls_.load(std::memory_order_relaxed); }

 protected:
  LocalTracer* live() const { return live_.load(std::memory_order_acquire); }
  LocalTracer* T() const {
    LocalTracer* t = live();
    if (!t) throw std::runtime_error("FAILED_PRECONDITION: no tree version is in yet");
    return t;
  }
  void Set(std::unique_ptr<LocalTracer> t) {
    tracer_ = std::move(t);
    live_.store(tracer_.get(), std::memory_order_release);
  }

 private:
  static LocalQuery Query(const std::string& tree, const std::optional<std::string>& precision, const std::optional<std::string>& alpha,
                          int threads, bool sample, LocalAnswerInfo* info) {
    if (threads < 0) throw std::invalid_argument(absl::StrCat("threads: ", threads, " is negative (0: the tracer's)"));
    LocalQuery q;
    q.tree = ParseTree(tree);
    q.precision = ParsePrecision(precision);
    q.alpha = ParseAlpha(alpha);
    q.threads = threads;
    q.sample = sample;
    q.info = info;
    return q;
  }

  std::unique_ptr<LocalTracer> tracer_;
  std::atomic<LocalTracer*> live_{nullptr};
  std::atomic<uint64_t> calls_{0};
};

class Tracer : public Engine {
 public:
  Tracer(const In& positions, const In& indices, int threads, const std::string& precision, const std::string& alpha, bool learn,
         double sample_share, uint64_t max_sampled_rays, uint64_t min_rebuild_rays, double rebuild_drift, int build_threads,
         int rotate_passes, bool refine, const std::string& pool) {
    size_t np = Checked(positions, "positions", Kind::kFloat32, 0);
    size_t ni = Checked(indices, "indices", Kind::kUint32, 0);
    LocalTracerOptions o;
    o.threads = threads;
    o.precision = ParsePrecision(precision).value_or(Precision::kFast);
    o.alpha = ParseAlpha(alpha).value_or(AlphaMode::kExact);
    o.learn = learn;
    o.sample_share = sample_share;
    o.max_sampled_rays = max_sampled_rays;
    o.min_rebuild_rays = min_rebuild_rays;
    o.rebuild_drift = rebuild_drift;
    o.build_threads = build_threads;
    o.rotate_passes = rotate_passes;
    o.refine = refine;
    if (!pool.empty()) o.parallel_for = NanothreadPool(pool);
    std::span<const float> p(static_cast<const float*>(positions.data()), np);
    std::span<const uint32_t> i(static_cast<const uint32_t*>(indices.data()), ni);
    absl::StatusOr<std::unique_ptr<LocalTracer>> t;
    {
      nb::gil_scoped_release release;  // the SAH build and Embree's scene
      t = LocalTracer::Create(p, i, o);
    }
    if (!t.ok()) Raise(t.status());
    Set(std::move(*t));
  }
};

/// Attached mode's engine (srdh/attached.py, srdh.AttachedTracer): the client's own copy of
/// the scene, prepared as the server prepares an upload, and the tracer over the tree bundles
/// the Python side receives from WatchTree (server/engine/tree_bundle.h: decoded and checked
/// here, as client/attached_tracer.cc does), swapped in one after another; the rays it samples
/// wait in a bounded queue for the Python side's ReportTraffic. No gRPC here: the transport is
/// the package's own grpcio channel (docs/clients.md, "srdh.AttachedTracer").
class Attached : public Engine {
 public:
  Attached(const In& positions, const In& indices, const std::string& scene_id, int threads, const std::string& precision,
           const std::string& alpha, bool learn, double sample_share, uint64_t max_queued_rays, const std::string& pool)
      : scene_id_(scene_id), max_queued_(max_queued_rays) {
    if (scene_id.empty()) throw std::invalid_argument("scene_id: empty");
    if (max_queued_rays == 0) throw std::invalid_argument("max_queued_rays: 0");
    if (!(sample_share >= 0 && sample_share <= 1)) throw std::invalid_argument(absl::StrCat("sample_share: ", sample_share, " is not in [0, 1]"));
    if (threads < 1) throw std::invalid_argument(absl::StrCat("threads: ", threads, " (at least 1)"));
    size_t np = Checked(positions, "positions", Kind::kFloat32, 0);
    size_t ni = Checked(indices, "indices", Kind::kUint32, 0);
    if (np % 3 != 0 || ni % 3 != 0)
      throw std::invalid_argument("positions and indices: lengths not multiples of 3 (x, y, z per vertex; 3 indices per triangle)");
    options_.threads = threads;
    options_.precision = ParsePrecision(precision).value_or(Precision::kFast);
    options_.alpha = ParseAlpha(alpha).value_or(AlphaMode::kExact);
    options_.learn = learn;
    options_.sample_share = sample_share;
    if (!pool.empty()) options_.parallel_for = NanothreadPool(pool);
    const float* p = static_cast<const float*>(positions.data());
    const uint32_t* i = static_cast<const uint32_t*>(indices.data());
    Scene scene;
    absl::Status s;
    {
      nb::gil_scoped_release release;
      scene.source = "positions and indices";
      scene.positions.resize(np / 3);
      for (size_t k = 0; k < scene.positions.size(); ++k) scene.positions[k] = Vec3{p[3 * k], p[3 * k + 1], p[3 * k + 2]};
      scene.indices.assign(i, i + ni);
      s = PrepareLocalScene(scene);
    }
    Check(s);
    scene_ = std::make_shared<const Scene>(std::move(scene));
  }

  /// One whole bundle of `version` (its chunks put together by the caller): decoded, checked
  /// and swapped in, or refused (the last good version keeps answering). (0, "") when swapped
  /// in, else (the absl status code, why): DATA_LOSS for a damaged bundle or one that goes
  /// back, FAILED_PRECONDITION for a scene that is not this copy.
  nb::tuple Apply(const In& bundle, uint64_t version) {
    size_t n = Checked(bundle, "bundle", Kind::kByte, 0);
    std::span<const uint8_t> bytes(static_cast<const uint8_t*>(bundle.data()), n);
    absl::Status s;
    {
      nb::gil_scoped_release release;  // decoding, checking, Embree's scene
      std::lock_guard<std::mutex> one(apply_mu_);
      s = ApplyLocked(bytes, version);
      std::lock_guard<std::mutex> lock(mu_);
      cv_.notify_all();
    }
    return nb::make_tuple(static_cast<int>(s.code()), std::string(s.message()));
  }

  bool HasTree() const { return live() != nullptr; }

  /// Waits without the GIL until a version of at least `version` answers.
  bool WaitForVersion(uint64_t version, double timeout_s) {
    auto ms = Millis(timeout_s);
    nb::gil_scoped_release release;
    std::unique_lock<std::mutex> lock(mu_);
    cv_.wait_for(lock, ms, [&] { return version_ >= version || closed_; });
    return version_ >= version;
  }

  /// Closing: WaitForVersion's waiters return (false unless the version is in).
  void Wake() {
    std::lock_guard<std::mutex> lock(mu_);
    closed_ = true;
    cv_.notify_all();
  }

  /// Up to `max_rays` queued rays, the oldest first, as packed bytes (32 a ray), taken out.
  nb::bytes TakeRays(uint64_t max_rays) {
    std::vector<Ray> rays;
    {
      std::lock_guard<std::mutex> lock(mu_);
      size_t n = std::min<size_t>(queue_.size(), max_rays);
      rays.assign(queue_.begin(), queue_.begin() + n);
      queue_.erase(queue_.begin(), queue_.begin() + n);
    }
    return nb::bytes(reinterpret_cast<const char*>(rays.data()), rays.size() * sizeof(Ray));
  }

  /// Rays TakeRays gave whose report failed, back in front, within the queue's bound (the
  /// oldest dropped first, counted).
  void PutBack(nb::bytes data) {
    if (data.size() % sizeof(Ray) != 0) throw std::invalid_argument("put_back: not whole rays");
    const Ray* r = reinterpret_cast<const Ray*>(data.c_str());
    std::lock_guard<std::mutex> lock(mu_);
    queue_.insert(queue_.begin(), r, r + data.size() / sizeof(Ray));
    while (queue_.size() > max_queued_) {
      queue_.pop_front();
      ++dropped_;
    }
  }

  /// The local stats, with queued_rays, dropped_rays, versions_received and bytes_held (the
  /// snapshot's scene and trees, and the queue).
  nb::dict AttachedStats() const {
    LocalTracer* t = live();
    nb::dict d = t ? LocalStats(t->Stats()) : nb::dict();
    uint64_t snapshot = t ? nb::cast<uint64_t>(d["bytes_held"]) : 0;
    std::lock_guard<std::mutex> lock(mu_);
    d["queued_rays"] = static_cast<uint64_t>(queue_.size());
    d["dropped_rays"] = dropped_;
    d["bytes_held"] = snapshot + queue_.size() * sizeof(Ray);
    d["calls"] = Calls();
    d["versions_received"] = received_;
    if (!t) d["version"] = uint64_t{0};
    return d;
  }

 private:
  absl::Status ApplyLocked(std::span<const uint8_t> bytes, uint64_t version) {
    absl::StatusOr<service::DecodedBundle> d = service::DecodeTreeBundle(bytes, *scene_, scene_id_);
    absl::Status s = d.status();
    LocalTracer* t = live();
    std::shared_ptr<const service::SceneSnapshot> current = t ? t->Snapshot() : nullptr;
    if (s.ok() && d->version != version) s = absl::DataLossError(absl::StrCat("tree bundle: version ", d->version, ", its chunks said ", version));
    if (s.ok() && current && d->version <= current->version)
      s = absl::DataLossError(absl::StrCat("tree bundle: version ", d->version, " goes back (", current->version, " answers)"));
    if (!s.ok()) return s;
    std::string checksum = d->sah_checksum;
    absl::StatusOr<std::shared_ptr<service::SceneSnapshot>> snap = service::SnapshotFromBundle(std::move(*d), scene_, current.get(), sah_checksum_);
    if (!snap.ok()) return snap.status();
    const uint64_t v = (*snap)->version;
    if (!t) {
      absl::StatusOr<std::unique_ptr<LocalTracer>> made =
          LocalTracer::CreateOver(std::move(*snap), options_, [this](std::span<const Ray> r) { Enqueue(r); });
      if (!made.ok()) return made.status();
      Set(std::move(*made));
    } else if (absl::Status swapped = t->Swap(std::move(*snap)); !swapped.ok()) {
      return swapped;
    }
    sah_checksum_ = checksum;
    std::lock_guard<std::mutex> lock(mu_);
    version_ = v;
    ++received_;  // with the version, so that a waiter woken by it sees both
    return absl::OkStatus();
  }

  void Enqueue(std::span<const Ray> rays) {
    std::lock_guard<std::mutex> lock(mu_);
    for (const Ray& r : rays) {
      if (queue_.size() >= max_queued_) {
        queue_.pop_front();  // the oldest go first: the newest rays are the camera's now
        ++dropped_;
      }
      queue_.push_back(r);
    }
  }

  const std::string scene_id_;
  const uint64_t max_queued_;
  LocalTracerOptions options_;
  std::shared_ptr<const Scene> scene_;
  std::mutex apply_mu_;  // one bundle at a time; sah_checksum_
  std::string sah_checksum_;
  mutable std::mutex mu_;  // everything below
  std::condition_variable cv_;
  uint64_t version_ = 0, dropped_ = 0, received_ = 0;
  bool closed_ = false;
  std::deque<Ray> queue_;
};


}  // namespace
}  // namespace srdh

NB_MODULE(_native, m) {
  using srdh::Attached;
  using srdh::Engine;
  using srdh::Tracer;
  m.doc() = "srdh::LocalTracer, the engine in Python's own process (use srdh.LocalTracer, srdh.AttachedTracer), and the service path's packing";
  srdh::BindWire(m);
  nb::class_<srdh::PoolPark>(m, "PoolPark")
      .def(nb::init<const std::string&>(), "library"_a)
      .def("release", &srdh::PoolPark::Release, nb::call_guard<nb::gil_scoped_release>());
  nb::class_<Engine>(m, "Engine")
      .def("occluded_columns", &Engine::OccludedColumns, "ox"_a.noconvert(), "oy"_a.noconvert(), "oz"_a.noconvert(), "dx"_a.noconvert(),
           "dy"_a.noconvert(), "dz"_a.noconvert(), "tmin"_a.noconvert().none(), "tmax"_a.noconvert(), "active"_a.noconvert().none(),
           "out"_a.noconvert(), "steps"_a.noconvert().none(), "tree"_a, "precision"_a.none(), "alpha"_a.none(), "threads"_a, "sample"_a,
           "skip_invalid"_a)
      .def("occluded_rays", &Engine::OccludedRays, "rays"_a.noconvert(), "out"_a.noconvert(), "steps"_a.noconvert().none(), "tree"_a,
           "precision"_a.none(), "alpha"_a.none(), "threads"_a, "sample"_a, "skip_invalid"_a)
      .def("intersect", &Engine::Intersect, "rays"_a.noconvert(), "hits"_a.noconvert(), "threads"_a)
      .def("submit_rays", &Engine::SubmitRays, "rays"_a.noconvert())
      .def("rebuild", &Engine::Rebuild)
      .def("wait_for_rebuild", &Engine::WaitForRebuild, "timeout_s"_a)
      .def("stats", &Engine::Stats)
      .def_prop_ro("version", &Engine::Version)
      .def_prop_ro("calls", &Engine::Calls);
  nb::class_<Tracer, Engine>(m, "Tracer")
      .def(nb::init<const srdh::In&, const srdh::In&, int, const std::string&, const std::string&, bool, double, uint64_t, uint64_t, double,
                    int, int, bool, const std::string&>(),
           "positions"_a.noconvert(), "indices"_a.noconvert(), "threads"_a, "precision"_a, "alpha"_a, "learn"_a, "sample_share"_a,
           "max_sampled_rays"_a, "min_rebuild_rays"_a, "rebuild_drift"_a, "build_threads"_a, "rotate_passes"_a, "refine"_a, "pool"_a);
  nb::class_<Attached, Engine>(m, "Attached")
      .def(nb::init<const srdh::In&, const srdh::In&, const std::string&, int, const std::string&, const std::string&, bool, double, uint64_t, const std::string&>(),
           "positions"_a.noconvert(), "indices"_a.noconvert(), "scene_id"_a, "threads"_a, "precision"_a, "alpha"_a, "learn"_a,
           "sample_share"_a, "max_queued_rays"_a, "pool"_a)
      .def("apply", &Attached::Apply, "bundle"_a.noconvert(), "version"_a)
      .def("has_tree", &Attached::HasTree)
      .def("wait_for_version", &Attached::WaitForVersion, "version"_a, "timeout_s"_a)
      .def("wake", &Attached::Wake)
      .def("take_rays", &Attached::TakeRays, "max_rays"_a)
      .def("put_back", &Attached::PutBack, "data"_a)
      .def("stats", &Attached::AttachedStats);
  // For the tests: the address an array's memory is read at, as the tracer would take it (the
  // same checks, no conversion), to show that nothing was copied on the way in.
  m.def(
      "_address_of", [](const srdh::In& a) { return reinterpret_cast<uintptr_t>(a.data()); }, "array"_a.noconvert());
}
