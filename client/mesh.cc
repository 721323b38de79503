#include "client/mesh.h"

#include <bit>
#include <chrono>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <string_view>

#include "absl/numeric/int128.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "client/client.h"
#include "core/util/scene_id.h"
#include "core/util/sha256.h"

namespace srdh::client {
namespace fs = std::filesystem;

// The wire's arrays are little-endian, and the server stores and hashes the bytes it gets.
static_assert(std::endian::native == std::endian::little, "the raw-triangle upload sends the arrays' memory as little-endian bytes");

namespace {

constexpr uint64_t kMaxVertices = (uint64_t{1} << 32) - 1;

std::string Decimal(absl::uint128 v) {
  std::string out;
  do out.insert(out.begin(), static_cast<char>('0' + static_cast<int>(v % 10))); while ((v /= 10) != 0);
  return out;
}

std::string Hex(const void* data, size_t size) {
  Sha256 h;
  h.Update(data, size);
  return h.HexDigest();
}

// --- .npy ---------------------------------------------------------------------------------

/// What a .npy header says: numpy's dict of descr, fortran_order and shape.
struct NpyHeader {
  std::string descr;
  bool fortran_order = false;
  std::vector<uint64_t> shape;
};

std::string ShapeText(const std::vector<uint64_t>& shape) {
  return shape.size() == 1 ? absl::StrCat("(", shape[0], ",)") : absl::StrCat("(", absl::StrJoin(shape, ", "), ")");
}

/// A parser of the Python literal numpy writes: {'descr': '<f4', 'fortran_order': False,
/// 'shape': (3, 3), } and nothing else (no nested dtypes, no other keys).
class HeaderParser {
 public:
  explicit HeaderParser(std::string_view s) : s_(s) {}

  absl::StatusOr<NpyHeader> Parse() {
    NpyHeader h;
    bool descr = false, fortran = false, shape = false;
    Skip();
    if (!Eat('{')) return Fault("the header is not a dict");
    for (;;) {
      Skip();
      if (Eat('}')) break;
      std::string key;
      if (!String(&key)) return Fault("a key of the header's dict is not a string");
      Skip();
      if (!Eat(':')) return Fault(absl::StrCat("no ':' after '", key, "'"));
      Skip();
      if (key == "descr") {
        if (descr) return Fault("'descr' twice");
        if (!String(&h.descr)) return Fault("descr is not a plain dtype string (a structured dtype is not taken)");
        descr = true;
      } else if (key == "fortran_order") {
        if (fortran) return Fault("'fortran_order' twice");
        if (Word("True")) h.fortran_order = true;
        else if (Word("False")) h.fortran_order = false;
        else return Fault("fortran_order is not True or False");
        fortran = true;
      } else if (key == "shape") {
        if (shape) return Fault("'shape' twice");
        if (absl::Status st = Shape(&h.shape); !st.ok()) return st;
        shape = true;
      } else {
        return Fault(absl::StrCat("unknown key '", key.substr(0, 40), "'"));
      }
      Skip();
      if (Eat(',')) continue;
      if (Eat('}')) break;
      return Fault("the dict's entries are not separated by ','");
    }
    Skip();
    if (at_ != s_.size()) return Fault("bytes after the header's dict");
    if (!descr || !fortran || !shape) return Fault("the header lacks descr, fortran_order or shape");
    return h;
  }

 private:
  absl::Status Fault(const std::string& what) const { return absl::InvalidArgumentError(absl::StrCat("header: ", what)); }
  void Skip() {
    while (at_ < s_.size() && (s_[at_] == ' ' || s_[at_] == '\n' || s_[at_] == '\t' || s_[at_] == '\r')) ++at_;
  }
  bool Eat(char c) {
    if (at_ < s_.size() && s_[at_] == c) return ++at_, true;
    return false;
  }
  bool Word(std::string_view w) {
    if (s_.substr(at_, w.size()) != w) return false;
    at_ += w.size();
    return true;
  }
  bool String(std::string* out) {
    if (at_ >= s_.size() || (s_[at_] != '\'' && s_[at_] != '"')) return false;
    char q = s_[at_++];
    size_t end = s_.find(q, at_);
    if (end == std::string_view::npos) return false;
    *out = std::string(s_.substr(at_, end - at_));
    at_ = end + 1;
    return out->find('\\') == std::string::npos;  // no escapes in the keys and dtypes numpy writes
  }
  absl::Status Shape(std::vector<uint64_t>* shape) {
    if (!Eat('(')) return Fault("shape is not a tuple");
    for (;;) {
      Skip();
      if (Eat(')')) return absl::OkStatus();
      if (at_ >= s_.size() || s_[at_] < '0' || s_[at_] > '9') return Fault("shape holds something other than non-negative integers");
      uint64_t v = 0;
      while (at_ < s_.size() && s_[at_] >= '0' && s_[at_] <= '9') {
        uint64_t d = static_cast<uint64_t>(s_[at_++] - '0');
        if (v > (UINT64_MAX - d) / 10) return Fault("a dimension of shape does not fit 64 bits");
        v = v * 10 + d;
      }
      if (at_ < s_.size() && s_[at_] == 'L') ++at_;  // Python 2's long suffix
      shape->push_back(v);
      if (shape->size() > 32) return Fault("shape has more than 32 dimensions");
      Skip();
      if (Eat(',')) continue;
      if (Eat(')')) return absl::OkStatus();
      return Fault("shape's dimensions are not separated by ','");
    }
  }

  std::string_view s_;
  size_t at_ = 0;
};

/// One (rows, 3) array of a .npy file: its dtype and its data bytes, checked against the file.
struct NpyData {
  std::string descr;
  uint64_t rows = 0;
  std::string bytes;
};

/// Reads `path` as a .npy file of shape (rows, 3) with one of `dtypes` (each `itemsize` bytes
/// or its own: the size is the dtype's digit). `what` names the array in the messages.
absl::StatusOr<NpyData> ReadNpy(const std::string& path, const char* what, const std::vector<std::string>& dtypes) {
  auto bad = [&](const std::string& why) { return absl::InvalidArgumentError(absl::StrCat(path, ": ", why)); };
  std::ifstream in(path, std::ios::binary);
  if (!in) return absl::NotFoundError(absl::StrCat(path, ": cannot open"));
  std::error_code ec;
  uint64_t file_size = fs::file_size(path, ec);
  if (ec) return absl::NotFoundError(absl::StrCat(path, ": ", ec.message()));
  char lead[12] = {};
  in.read(lead, std::min<uint64_t>(file_size, sizeof lead));
  if (file_size < 6 || std::memcmp(lead, "\x93NUMPY", 6) != 0)
    return bad("not a .npy file (no \\x93NUMPY magic); save it with numpy.save, or give --raw for raw little-endian files");
  if (file_size < 10) return bad(absl::StrCat("truncated: ", file_size, " bytes, shorter than the .npy preamble"));
  int major = static_cast<uint8_t>(lead[6]), minor = static_cast<uint8_t>(lead[7]);
  if (major < 1 || major > 3 || minor != 0) return bad(absl::StrCat(".npy format version ", major, ".", minor, "; 1.0, 2.0 and 3.0 are read"));
  uint64_t prefix = major == 1 ? 10 : 12;
  if (file_size < prefix) return bad(absl::StrCat("truncated: ", file_size, " bytes, shorter than the ", prefix, "-byte preamble"));
  uint64_t header_len = major == 1 ? uint64_t(uint8_t(lead[8])) | uint64_t(uint8_t(lead[9])) << 8
                                   : uint64_t(uint8_t(lead[8])) | uint64_t(uint8_t(lead[9])) << 8 | uint64_t(uint8_t(lead[10])) << 16 |
                                         uint64_t(uint8_t(lead[11])) << 24;
  if (header_len > file_size - prefix)
    return bad(absl::StrCat("the header's length ", header_len, " runs past the end of the file (", file_size, " bytes)"));
  std::string text(header_len, '\0');
  in.seekg(static_cast<std::streamoff>(prefix));
  in.read(text.data(), static_cast<std::streamsize>(header_len));
  if (!in) return bad("cannot read the header");
  absl::StatusOr<NpyHeader> h = HeaderParser(text).Parse();
  if (!h.ok()) return bad(std::string(h.status().message()));
  if (std::find(dtypes.begin(), dtypes.end(), h->descr) == dtypes.end())
    return bad(absl::StrCat(what, ": dtype '", h->descr.substr(0, 40), "'; want ", absl::StrJoin(dtypes, " or "),
                            std::string_view(what) == "positions" ? " (positions.astype('<f4'))" : ""));
  if (h->fortran_order)
    return bad(absl::StrCat(what, ": fortran_order True (column-major); save a C-order array: numpy.ascontiguousarray(", what, ")"));
  if (h->shape.size() != 2 || h->shape[1] != 3)
    return bad(absl::StrCat(what, ": shape ", ShapeText(h->shape), "; want (", std::string_view(what) == "positions" ? "N" : "M",
                            ", 3): ", std::string_view(what) == "positions" ? "x y z per vertex" : "three vertex indices per triangle"));
  const uint64_t itemsize = static_cast<uint64_t>(h->descr.back() - '0'), rows = h->shape[0];
  const uint64_t data_size = file_size - prefix - header_len;
  if (rows > UINT64_MAX / (3 * itemsize))
    return bad(absl::StrCat(what, ": shape ", ShapeText(h->shape), " of ", h->descr, " is more bytes than 64 bits count"));
  const uint64_t want = rows * 3 * itemsize;
  if (want != data_size)
    return bad(absl::StrCat(want > data_size ? "truncated: " : "", "shape ", ShapeText(h->shape), " of ", h->descr, " is ", want,
                            " bytes of data but the file holds ", data_size, " after its header"));
  if (rows * 12 > kMaxMeshMessageBytes)
    return bad(absl::StrCat(what, ": ", rows, " rows are ", rows * 12, " bytes on the wire, past the ", kMaxMeshMessageBytes >> 20,
                            " MiB of one message (a raw upload is one message); upload an OBJ or glTF file instead"));
  NpyData out{h->descr, rows, std::string(want, '\0')};
  in.read(out.bytes.data(), static_cast<std::streamsize>(want));
  if (!in) return bad("cannot read the data");
  return out;
}

absl::StatusOr<std::string> ReadRaw(const std::string& path, const char* what, const char* unit) {
  std::error_code ec;
  uint64_t size = fs::file_size(path, ec);
  if (ec) return absl::NotFoundError(absl::StrCat(path, ": ", ec.message()));
  if (size % 12 != 0)
    return absl::InvalidArgumentError(absl::StrCat(path, ": ", size, " bytes is not a whole number of ", unit, " (12 bytes each)"));
  if (size > kMaxMeshMessageBytes)
    return absl::InvalidArgumentError(absl::StrCat(path, ": ", what, ": ", size, " bytes, past the ", kMaxMeshMessageBytes >> 20,
                                                   " MiB of one message (a raw upload is one message)"));
  absl::StatusOr<std::string> bytes = ReadFile(path);
  if (bytes.ok() && bytes->size() != size) return absl::InvalidArgumentError(absl::StrCat(path, ": changed while read"));
  return bytes;
}

template <class T>
std::vector<T> FromBytes(const std::string& b) {
  std::vector<T> v(b.size() / sizeof(T));
  if (!v.empty()) std::memcpy(v.data(), b.data(), v.size() * sizeof(T));
  return v;
}

}  // namespace

absl::Status CheckMesh(std::span<const float> p, std::span<const uint32_t> t) {
  if (p.size() % 3 != 0)
    return absl::InvalidArgumentError(absl::StrCat("positions: ", p.size(), " floats is not x y z per vertex (a multiple of 3)"));
  if (t.size() % 3 != 0)
    return absl::InvalidArgumentError(absl::StrCat("indices: ", t.size(), " indices is not three per triangle (a multiple of 3)"));
  if (t.empty()) return absl::InvalidArgumentError("indices: no triangles");
  const uint64_t vertices = p.size() / 3, triangles = t.size() / 3;
  if (vertices > kMaxVertices)
    return absl::InvalidArgumentError(absl::StrCat("positions: ", vertices, " vertices; uint32 indices reach at most ", kMaxVertices));
  // In 128 bits: no count a span can hold wraps the sum to under the limit.
  const absl::uint128 size = absl::uint128(p.size()) * 4 + absl::uint128(t.size()) * 4 + kMeshFraming;
  if (size > kMaxMeshMessageBytes)
    return absl::InvalidArgumentError(absl::StrCat("mesh: ", vertices, " vertices and ", triangles, " triangles are ", Decimal(size),
                                                   " bytes, past the ", kMaxMeshMessageBytes >> 20,
                                                   " MiB of one message (a raw upload is one message); upload it as an OBJ or glTF file instead"));
  for (size_t i = 0; i < p.size(); ++i)
    if (!std::isfinite(p[i])) {
      size_t v = i / 3;
      return absl::InvalidArgumentError(absl::StrCat("positions: vertex ", v, " (", p[3 * v], ", ", p[3 * v + 1], ", ", p[3 * v + 2], ") is not finite"));
    }
  for (size_t i = 0; i < t.size(); ++i)
    if (t[i] >= vertices) {
      size_t k = i / 3;
      uint32_t worst = std::max({t[3 * k], t[3 * k + 1], t[3 * k + 2]});
      return absl::InvalidArgumentError(absl::StrCat("indices: triangle ", k, " uses vertex ", worst, " but there are only ", vertices, " vertices"));
    }
  return absl::OkStatus();
}

absl::StatusOr<std::string> RawSceneIdOf(std::span<const float> p, std::span<const uint32_t> t) {
  if (absl::Status s = CheckMesh(p, t); !s.ok()) return s;
  return srdh::SceneIdOf("", {{"indices.u32", Hex(t.data(), t.size_bytes()), t.size_bytes()},
                              {"positions.f32", Hex(p.data(), p.size_bytes()), p.size_bytes()}});
}

absl::StatusOr<std::vector<float>> ReadNpyPositions(const std::string& path) {
  absl::StatusOr<NpyData> d = ReadNpy(path, "positions", {"<f4"});
  if (!d.ok()) return d.status();
  return FromBytes<float>(d->bytes);
}

absl::StatusOr<std::vector<uint32_t>> ReadNpyIndices(const std::string& path) {
  absl::StatusOr<NpyData> d = ReadNpy(path, "indices", {"<u4", "<i4", "<i8", "<u8"});
  if (!d.ok()) return d.status();
  const bool is_signed = d->descr[1] == 'i';
  std::vector<uint32_t> out(d->rows * 3);
  auto bad = [&](size_t i, const std::string& value) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": indices: triangle ", i / 3, " has index ", value,
                                                   is_signed && value[0] == '-' ? " (negative)" : ", past uint32's 4294967295"));
  };
  if (d->descr.back() == '4') {
    std::memcpy(out.data(), d->bytes.data(), d->bytes.size());
    if (is_signed)
      for (size_t i = 0; i < out.size(); ++i)
        if (out[i] > uint32_t{INT32_MAX}) return bad(i, absl::StrCat(static_cast<int32_t>(out[i])));
    return out;
  }
  for (size_t i = 0; i < out.size(); ++i) {
    uint64_t v;
    std::memcpy(&v, d->bytes.data() + 8 * i, 8);
    if (is_signed && static_cast<int64_t>(v) < 0) return bad(i, absl::StrCat(static_cast<int64_t>(v)));
    if (v > kMaxVertices) return bad(i, absl::StrCat(v));
    out[i] = static_cast<uint32_t>(v);
  }
  return out;
}

absl::StatusOr<MeshArrays> ReadMeshFiles(const std::string& positions_path, const std::string& indices_path, bool raw) {
  MeshArrays m;
  if (raw) {
    absl::StatusOr<std::string> p = ReadRaw(positions_path, "positions", "float32 x y z vertices");
    if (!p.ok()) return p.status();
    absl::StatusOr<std::string> t = ReadRaw(indices_path, "indices", "uint32 triangles");
    if (!t.ok()) return t.status();
    m.positions_xyz = FromBytes<float>(*p);
    m.indices = FromBytes<uint32_t>(*t);
    return m;
  }
  absl::StatusOr<std::vector<float>> p = ReadNpyPositions(positions_path);
  if (!p.ok()) return p.status();
  absl::StatusOr<std::vector<uint32_t>> t = ReadNpyIndices(indices_path);
  if (!t.ok()) return t.status();
  m.positions_xyz = std::move(*p);
  m.indices = std::move(*t);
  return m;
}

absl::StatusOr<v1::SceneInfo> Client::UploadMesh(std::span<const float> positions_xyz, std::span<const uint32_t> indices,
                                                 const std::string& name, v1::Precision default_precision) {
  if (!v1::Precision_IsValid(default_precision))
    return absl::InvalidArgumentError(absl::StrCat("default_precision: ", static_cast<int>(default_precision), " is not a srdh.v1.Precision"));
  if (absl::Status s = CheckMesh(positions_xyz, indices); !s.ok()) return s;
  v1::UploadSceneChunk head;
  head.mutable_header()->set_positions(reinterpret_cast<const char*>(positions_xyz.data()), positions_xyz.size_bytes());
  head.mutable_header()->set_indices(reinterpret_cast<const char*>(indices.data()), indices.size_bytes());
  head.mutable_header()->set_name(name.empty() ? "mesh" : name);
  head.mutable_header()->set_default_precision(default_precision);
  grpc::ClientContext ctx;
  if (call_.timeout_seconds > 0)
    ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::microseconds(static_cast<int64_t>(call_.timeout_seconds * 1e6)));
  for (const auto& [k, v] : call_.metadata) ctx.AddMetadata(k, v);
  v1::SceneInfo info;
  auto writer = stub_->UploadScene(&ctx, &info);
  writer->Write(head);
  writer->WritesDone();
  grpc::Status s = writer->Finish();
  if (!s.ok()) return absl::Status(static_cast<absl::StatusCode>(s.error_code()), s.error_message());
  return info;
}

}  // namespace srdh::client
