#include "http/stats_json.h"

#include <cfloat>
#include <cmath>
#include <cstdio>
#include <cstdlib>

#include "absl/strings/str_cat.h"

namespace srdh::service {
namespace {

/// One JSON object being written: fields in the proto's order, separated by commas.
class Object {
 public:
  explicit Object(std::string& out) : out_(out) { out_ += '{'; }
  ~Object() { out_ += '}'; }
  /// Starts a field: its name and colon.
  std::string& Key(const char* name) {
    if (!first_) out_ += ',';
    first_ = false;
    absl::StrAppend(&out_, "\"", name, "\":");
    return out_;
  }
  void Str(const char* name, const std::string& v);
  void U64(const char* name, uint64_t v) { absl::StrAppend(&Key(name), "\"", v, "\""); }  // 64-bit integers are strings in proto JSON
  void Dbl(const char* name, double v);
  void Phase(const char* name, int phase) {
    const char* n = PhaseName(phase);
    if (*n) Str(name, n);
    else absl::StrAppend(&Key(name), phase);
  }
  template <class T, class F>
  void Array(const char* name, const std::vector<T>& items, F write) {
    std::string& o = Key(name);
    o += '[';
    for (size_t i = 0; i < items.size(); ++i) {
      if (i) out_ += ',';
      write(items[i]);
    }
    out_ += ']';
  }

 private:
  std::string& out_;
  bool first_ = true;
};

void Escape(std::string& out, const std::string& s) {
  out += '"';
  for (unsigned char c : s) {
    switch (c) {
      case '"': out += "\\\""; break;
      case '\\': out += "\\\\"; break;
      case '\b': out += "\\b"; break;
      case '\f': out += "\\f"; break;
      case '\n': out += "\\n"; break;
      case '\r': out += "\\r"; break;
      case '\t': out += "\\t"; break;
      case '<': out += "\\u003c"; break;
      case '>': out += "\\u003e"; break;
      default:
        if (c < 0x20 || c == 0x7f) {
          char buf[8];
          std::snprintf(buf, sizeof buf, "\\u%04x", c);
          out += buf;
        } else {
          out += static_cast<char>(c);
        }
    }
  }
  out += '"';
}

void Object::Str(const char* name, const std::string& v) { Escape(Key(name), v); }

/// A double as protobuf prints one: the shortest of %.15g and %.17g that reads back the same;
/// NaN and the infinities as strings.
void Object::Dbl(const char* name, double v) {
  std::string& o = Key(name);
  if (std::isnan(v)) { o += "\"NaN\""; return; }
  if (std::isinf(v)) { o += v > 0 ? "\"Infinity\"" : "\"-Infinity\""; return; }
  char buf[32];
  std::snprintf(buf, sizeof buf, "%.*g", DBL_DIG, v);
  if (std::strtod(buf, nullptr) != v) std::snprintf(buf, sizeof buf, "%.*g", DBL_DIG + 2, v);
  o += buf;
}

void Latency(std::string& out, const LatencyReport& l) {
  Object o(out);
  o.Dbl("p50_ms", l.p50_ms);
  o.Dbl("p90_ms", l.p90_ms);
  o.Dbl("p99_ms", l.p99_ms);
}

void Tree(std::string& out, const TreeReport& t) {
  Object o(out);
  o.U64("version", t.version);
  o.Str("tree", t.tree);
  o.U64("queries", t.queries);
  o.U64("rays", t.rays);
  o.U64("occluded", t.occluded);
  o.Dbl("occluded_fraction", t.occluded_fraction);
  o.U64("traversal_steps", t.traversal_steps);
  o.Dbl("steps_per_ray", t.steps_per_ray);
  o.Dbl("rays_per_second", t.rays_per_second);
  o.Key("latency");
  Latency(out, t.latency);
  o.U64("counted_rays", t.counted_rays);
  o.U64("wide_nodes", t.wide_nodes);
  o.U64("wide_counted_rays", t.wide_counted_rays);
  o.Array("by_batch", t.by_batch, [&](const BatchLatencyReport& b) {
    Object bo(out);
    bo.U64("max_rays", b.max_rays);
    bo.U64("batches", b.batches);
    bo.Key("latency");
    Latency(out, b.latency);
  });
  o.Dbl("busy_seconds", t.busy_seconds);
}

void Rebuild(std::string& out, const RebuildReport& r) {
  Object o(out);
  o.Str("job_id", r.job_id);
  o.Str("scene_id", r.scene_id);
  o.Phase("phase", r.phase);
  o.Dbl("progress", r.progress);
  o.Dbl("eta_seconds", r.eta_seconds);
  o.U64("ray_set_size", r.ray_set_size);
  o.Dbl("predicted_step_reduction", r.predicted_step_reduction);
  o.Dbl("observed_step_reduction", r.observed_step_reduction);
  o.U64("version", r.version);
  o.Str("error", r.error);
  o.Dbl("all_hits_ms", r.all_hits_ms);
  o.Dbl("build_ms", r.build_ms);
  o.Str("note", r.note);
  o.Str("replica", r.replica);
  o.U64("restricted_subtrees", r.restricted_subtrees);
}

void Scene(std::string& out, const SceneReport& s) {
  Object o(out);
  o.Str("scene_id", s.scene_id);
  o.Array("trees", s.trees, [&](const TreeReport& t) { Tree(out, t); });
  o.Array("rebuilds", s.rebuilds, [&](const RebuildRecordReport& r) {
    Object ro(out);
    ro.Str("job_id", r.job_id);
    ro.U64("version", r.version);
    ro.Phase("phase", r.phase);
    ro.U64("ray_set_size", r.ray_set_size);
    ro.Dbl("build_ms", r.build_ms);
    ro.Dbl("predicted_step_reduction", r.predicted_step_reduction);
    ro.Str("error", r.error);
    ro.Dbl("observed_step_reduction", r.observed_step_reduction);
    ro.U64("observed_rays", r.observed_rays);
  });
  o.Str("auto_tree", s.auto_tree);
  o.Str("auto_reason", s.auto_reason);
  o.Array("timings", s.timings, [&](const TreeTiming& t) {
    Object to(out);
    to.Str("tree", t.tree);
    to.Str("layout", t.layout);
    to.Dbl("rays_per_second", t.rays_per_second);
    to.U64("sample_rays", t.sample_rays);
  });
  o.Str("simd", s.simd);
  o.U64("ray_set_size", s.ray_set_size);
  o.U64("rays_since_rebuild", s.rays_since_rebuild);
  if (s.rebuild) {
    o.Key("rebuild");
    Rebuild(out, *s.rebuild);
  }
  o.Str("name", s.name);
  o.U64("version", s.version);
  o.Str("auto_layout", s.auto_layout);
  o.Key("attached");
  Object ao(out);
  ao.U64("watchers", s.attached.watchers);
  ao.U64("rays_answered", s.attached.rays_answered);
  ao.U64("batches", s.attached.batches);
  ao.U64("rays_sampled", s.attached.rays_sampled);
  ao.U64("reports", s.attached.reports);
  ao.U64("bundles_sent", s.attached.bundles_sent);
  ao.U64("bundle_bytes_sent", s.attached.bundle_bytes_sent);
}

}  // namespace

std::string StatsJson(const StatsReport& report) {
  std::string out;
  {
    Object o(out);
    o.Array("scenes", report.scenes, [&](const SceneReport& s) { Scene(out, s); });
  }
  return out;
}

}  // namespace srdh::service
