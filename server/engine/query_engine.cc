#include "engine/query_engine.h"

#include <algorithm>
#include <chrono>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"

namespace srdh::service {
namespace {

/// The wide tree one ray at a time, or with `stream` as octant ray streams (the default
/// StreamParams; the same answers). Counted, both give the nodes visited per ray.
TraceStats WideOccluded(const WideTree& t, const SceneSnapshot& s, std::span<const Ray> rays, const KindQuery& q, bool stream,
                        uint8_t* occ) {
  TraceOptions o{.threads = q.threads, .precision = q.precision, .alpha = q.alpha};
  if (stream) o.stream = StreamParams{};
  if (!q.count_wide) return t.Occluded(*s.scene, rays, o, occ);
  WideCounters wc;
  TraceStats st = t.Occluded(*s.scene, rays, o, occ, &wc);
  st.wide_nodes = wc.nodes_visited;
  return st;
}

bool WalksWide(KindLayout l) { return l == KindLayout::kWide || l == KindLayout::kStream; }

// Never destroyed: a rebuild worker still running at process exit (a harness that exits
// without stopping its RebuildManager, fuzz_rpc) must not read a destroyed registry.
const std::vector<TreeKind>& kKinds = *new std::vector<TreeKind>{
    {"srdh-wide", TreeId::kSrdh, KindLayout::kWide, false,
     [](const SceneSnapshot& s) { return s.srdh_wide != nullptr; },
     [](const SceneSnapshot& s) -> uint64_t { return s.srdh_wide ? s.srdh_wide->MemoryBytes() : 0; },
     [](const SceneSnapshot& s, std::span<const Ray> r, const KindQuery& q, uint8_t* occ, uint32_t*) { return WideOccluded(*s.srdh_wide, s, r, q, false, occ); },
     [](const SceneSnapshot& s) { return std::string(LayoutName(s.srdh_wide->layout)); }},
    // The stream kinds walk the wide kinds' trees: they hold no memory of their own (0 here,
    // so that TreeBytes counts each wide tree once) and add to the same counters.
    {"srdh-stream", TreeId::kSrdh, KindLayout::kStream, false,
     [](const SceneSnapshot& s) { return s.srdh_wide != nullptr; },
     [](const SceneSnapshot&) -> uint64_t { return 0; },
     [](const SceneSnapshot& s, std::span<const Ray> r, const KindQuery& q, uint8_t* occ, uint32_t*) { return WideOccluded(*s.srdh_wide, s, r, q, true, occ); },
     [](const SceneSnapshot& s) { return std::string(LayoutName(s.srdh_wide->layout)) + "-stream"; }},
    {"sah-wide", TreeId::kSah, KindLayout::kWide, false,
     [](const SceneSnapshot& s) { return s.sah_wide != nullptr; },
     [](const SceneSnapshot& s) -> uint64_t { return s.sah_wide ? s.sah_wide->MemoryBytes() : 0; },
     [](const SceneSnapshot& s, std::span<const Ray> r, const KindQuery& q, uint8_t* occ, uint32_t*) { return WideOccluded(*s.sah_wide, s, r, q, false, occ); },
     [](const SceneSnapshot& s) { return std::string(LayoutName(s.sah_wide->layout)); }},
    {"sah-stream", TreeId::kSah, KindLayout::kStream, false,
     [](const SceneSnapshot& s) { return s.sah_wide != nullptr; },
     [](const SceneSnapshot&) -> uint64_t { return 0; },  // sah-wide's tree
     [](const SceneSnapshot& s, std::span<const Ray> r, const KindQuery& q, uint8_t* occ, uint32_t*) { return WideOccluded(*s.sah_wide, s, r, q, true, occ); },
     [](const SceneSnapshot& s) { return std::string(LayoutName(s.sah_wide->layout)) + "-stream"; }},
    {"embree", TreeId::kEmbree, KindLayout::kEmbree, false,
     [](const SceneSnapshot& s) { return s.embree != nullptr; },
     [](const SceneSnapshot& s) -> uint64_t { return s.sah ? s.sah->MemoryBytes() : 0; },  // Embree's own tree: about the binary tree's size
     [](const SceneSnapshot& s, std::span<const Ray> r, const KindQuery& q, uint8_t* occ, uint32_t*) {
       // Embree's scene is built robust and answers robust: the ends of [tmin, tmax] too.
       return TraceOccludedEmbree(*s.embree, r, EmbreeVariant::kOccluded1M, q.threads, occ, q.alpha, Precision::kRobust);
     },
     [](const SceneSnapshot&) { return std::string(); }, Precision::kRobust},
    {"srdh", TreeId::kSrdh, KindLayout::kBinary, true,
     [](const SceneSnapshot& s) { return s.srdh != nullptr; },
     [](const SceneSnapshot& s) -> uint64_t { return s.srdh ? s.srdh->MemoryBytes() : 0; },
     [](const SceneSnapshot& s, std::span<const Ray> r, const KindQuery& q, uint8_t* occ, uint32_t* steps) {
       return TraceOccluded(*s.srdh, *s.scene, r, {.kernel = Kernel::kStored, .seed = q.seed, .threads = q.threads, .precision = q.precision, .alpha = q.alpha}, occ, steps);
     },
     [](const SceneSnapshot&) { return std::string("binary"); }},
    {"sah", TreeId::kSah, KindLayout::kBinary, true,
     [](const SceneSnapshot& s) { return s.sah != nullptr; },
     [](const SceneSnapshot& s) -> uint64_t { return s.sah ? s.sah->MemoryBytes() : 0; },
     [](const SceneSnapshot& s, std::span<const Ray> r, const KindQuery& q, uint8_t* occ, uint32_t* steps) {
       return TraceOccluded(*s.sah, *s.scene, r, {.kernel = q.kernel, .seed = q.seed, .threads = q.threads, .precision = q.precision, .alpha = q.alpha}, occ, steps);
     },
     [](const SceneSnapshot&) { return std::string("binary"); }},
};

}  // namespace

const char* StatsModeName(StatsMode m) {
  switch (m) {
    case StatsMode::kSampled: return "sampled";
    case StatsMode::kExact: return "exact";
    case StatsMode::kOff: return "off";
  }
  return "?";
}

const char* TreeIdName(TreeId t) {
  switch (t) {
    case TreeId::kSrdh: return "srdh";
    case TreeId::kSah: return "sah";
    case TreeId::kEmbree: return "embree";
    default: return "auto";
  }
}

const std::vector<TreeKind>& TreeKinds() { return kKinds; }

std::vector<std::string> TreeNames() {
  std::vector<std::string> out;
  for (const TreeKind& k : kKinds)
    if (std::find(out.begin(), out.end(), TreeIdName(k.tree)) == out.end()) out.push_back(TreeIdName(k.tree));
  return out;
}

const TreeKind* FindKind(TreeId tree, KindLayout layout) {
  for (const TreeKind& k : kKinds)
    if (k.tree == tree && k.layout == layout) return &k;
  return nullptr;
}

absl::StatusOr<QueryResult> AnswerOccluded(const SceneSnapshot& snap, std::span<const Ray> rays, const QueryOptions& o,
                                           std::chrono::steady_clock::time_point started) {
  TreeId tree = o.tree;
  std::optional<KindLayout> layout = o.layout;
  if (tree == TreeId::kAuto) {
    tree = snap.auto_tree;
    // Steps are counted on our trees only: AUTO with want_steps is the best of those.
    if (o.want_steps && tree == TreeId::kEmbree) tree = snap.srdh ? TreeId::kSrdh : TreeId::kSah;
    // With no layout named, the kind that measured fastest (wide or stream) answers.
    else if (!layout && !o.want_steps && tree != TreeId::kEmbree) layout = snap.auto_layout;
  }
  if (tree != TreeId::kSah && tree != TreeId::kSrdh && tree != TreeId::kEmbree)
    return absl::InvalidArgumentError(absl::StrCat("tree: unknown value ", static_cast<int>(o.tree)));
  if (tree == TreeId::kSrdh && !snap.srdh)
    return absl::FailedPreconditionError(absl::StrCat("scene ", o.scene_id, " has no SRDH tree yet (SubmitRays, then Rebuild)"));
  if (o.want_steps && tree == TreeId::kEmbree) return absl::InvalidArgumentError("want_steps: Embree's traversal is not counted");
  // With AUTO, the SAH tree answers under its best measured order.
  Kernel kernel = o.tree == TreeId::kAuto || !o.kernel ? snap.sah_kernel : *o.kernel;
  if (layout == KindLayout::kEmbree) return absl::InvalidArgumentError("layout: Embree's layout is only Embree's");
  if (layout && WalksWide(*layout) && o.want_steps)
    return absl::InvalidArgumentError("want_steps counts the binary traversal's steps; ask for layout binary (or default)");
  if (layout && WalksWide(*layout) && tree == TreeId::kSah && kernel != snap.sah_kernel)
    return absl::InvalidArgumentError(absl::StrCat("layout ", *layout == KindLayout::kStream ? "stream" : "wide",
                                                   ": the wide SAH tree keeps the order ", std::string(KernelName(snap.sah_kernel)),
                                                   "; kernel ", std::string(KernelName(kernel)), " needs layout binary"));
  if (!layout) layout = o.want_steps || (tree == TreeId::kSah && kernel != snap.sah_kernel) ? KindLayout::kBinary : KindLayout::kWide;
  if (tree == TreeId::kEmbree) layout = KindLayout::kEmbree;
  const TreeKind* kind = FindKind(tree, *layout);
  if (!kind || !kind->available(snap))
    return absl::FailedPreconditionError(absl::StrCat("scene ", o.scene_id, " has no ", kind ? kind->name : TreeIdName(tree), " tree"));
  QueryResult out;
  out.kind = kind;
  out.precision = kind->fixed_precision.value_or(o.precision);
  out.occluded.resize(rays.size());
  if (o.want_steps) out.steps.resize(rays.size());
  KindQuery q{.kernel = kernel, .seed = o.seed, .threads = o.threads, .precision = o.precision, .alpha = o.alpha,
              .count_wide = o.stats == StatsMode::kExact};
  size_t chunk = std::max<size_t>(1, o.chunk_rays);
  for (size_t b = 0; b < rays.size(); b += chunk) {
    if (b > 0 && o.cancelled && o.cancelled()) return absl::CancelledError("the call was cancelled or its deadline passed");
    std::span<const Ray> part = rays.subspan(b, std::min(chunk, rays.size() - b));
    TraceStats p = kind->occluded(snap, part, q, out.occluded.data() + b, out.steps.empty() ? nullptr : out.steps.data() + b);
    out.stats.rays += p.rays;
    out.stats.occluded += p.occluded;
    out.stats.counters += p.counters;
    out.stats.seconds += p.seconds;
    out.stats.wide_nodes += p.wide_nodes;
  }
  if (o.cancelled && o.cancelled()) return absl::CancelledError("the call was cancelled or its deadline passed");
  if (o.record_stats) RecordCall(snap, *kind, out.stats, o, started);
  return out;
}

void RecordCall(const SceneSnapshot& snap, const TreeKind& kind, const TraceStats& stats, const QueryOptions& o,
                std::chrono::steady_clock::time_point started) {
  if (o.stats == StatsMode::kOff) return;  // no statistics work at all
  TreeCounters& c = snap.stats->of(kind.tree);
  c.Record(stats.rays, stats.occluded, stats.counters.traversal_steps,
           std::chrono::duration_cast<std::chrono::nanoseconds>(std::chrono::steady_clock::now() - started).count(), kind.counted);
  if (o.stats == StatsMode::kExact && WalksWide(kind.layout)) c.RecordWide(stats.rays, stats.wide_nodes);
}

void ChooseAutoTree(SceneSnapshot& snap, std::span<const Ray> rays) {
  // An even sample of the ray set, one thread, best of 5 runs per kind, the kinds in turn in
  // each of 5 rounds (a slow spell of a shared machine falls on every kind, not on one): what
  // TREE_AUTO serves is chosen by measured time, not by steps.
  constexpr size_t kSample = 16384;
  std::vector<Ray> sample;
  size_t stride = std::max<size_t>(1, rays.size() / kSample);
  for (size_t i = 0; i < rays.size() && sample.size() < kSample; i += stride) sample.push_back(rays[i]);
  snap.timings.clear();
  if (sample.empty()) {
    snap.auto_tree = TreeId::kEmbree;
    snap.auto_layout = KindLayout::kEmbree;
    snap.auto_reason = "the ray set is empty: Embree answers until a rebuild has rays to time the trees on";
    return;
  }
  std::vector<uint8_t> occ(sample.size());
  const TreeKind* best = nullptr;
  size_t best_row = 0;
  double best_rate = 0;
  std::vector<const TreeKind*> kinds;
  for (const TreeKind& k : kKinds)
    if (!k.counted && k.available(snap)) kinds.push_back(&k);  // the fast paths only
  std::vector<double> rates(kinds.size(), 0);
  for (int round = 0; round < 5; ++round)
    for (size_t j = 0; j < kinds.size(); ++j) {
      TraceStats st = kinds[j]->occluded(snap, sample, {.kernel = snap.sah_kernel, .threads = 1}, occ.data(), nullptr);
      if (st.seconds > 0) rates[j] = std::max(rates[j], st.rays / st.seconds);
    }
  for (size_t j = 0; j < kinds.size(); ++j) {
    snap.timings.push_back({TreeIdName(kinds[j]->tree), kinds[j]->layout_name(snap), rates[j], sample.size()});
    if (!best || rates[j] > best_rate) best = kinds[j], best_row = snap.timings.size() - 1, best_rate = rates[j];
  }
  snap.auto_tree = best->tree;
  snap.auto_layout = best->layout;
  auto label = [](const TreeTiming& t) { return t.layout.empty() ? t.tree : absl::StrCat(t.tree, " ", t.layout); };
  std::string others;
  for (size_t i = 0; i < snap.timings.size(); ++i)
    if (i != best_row)
      absl::StrAppend(&others, others.empty() ? "" : ", ", label(snap.timings[i]), " ", absl::StrFormat("%.2f", snap.timings[i].rays_per_second / 1e6));
  snap.auto_reason = absl::StrFormat("fastest on %zu rays of the ray set, one thread: %s %.2f Mrays/s (%s)", sample.size(),
                                     label(snap.timings[best_row]), best_rate / 1e6, others);
}

const TreeKind* AutoKind(const SceneSnapshot& snap) {
  TreeId tree = snap.auto_tree;
  if (tree == TreeId::kEmbree) return FindKind(tree, KindLayout::kEmbree);
  return FindKind(tree, snap.auto_layout.value_or(KindLayout::kWide));
}

uint64_t TreeBytes(const SceneSnapshot& snap) {
  uint64_t b = 0;
  for (const TreeKind& k : kKinds) b += k.memory(snap);
  return b;
}

}  // namespace srdh::service
