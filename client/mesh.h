// Raw triangles from memory: the checks a raw-triangle upload passes before it is sent, the id
// the server gives it, and the arrays read from .npy files or raw little-endian files (for the
// CLI's upload-mesh). Client::UploadMesh (client/client.h) sends them; the Python package's
// mesh_arrays, raw_scene_id_of and Client.upload_mesh are the same checks, id and message.
#pragma once

#include <cstdint>
#include <span>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"

namespace srdh::client {

/// A raw-triangle upload is one UploadSceneChunk (the header carries both arrays), so it must
/// fit one gRPC message: the client's send limit, which is also the server's default
/// --max-message-mib. The server's --max-scene-mib and --max-triangles apply after it.
inline constexpr uint64_t kMaxMeshMessageBytes = uint64_t{64} << 20;
/// The message's tags and lengths, with room for the name, counted against that limit.
inline constexpr uint64_t kMeshFraming = 64;

/// INVALID_ARGUMENT naming the problem when the arrays are not a mesh the server takes as
/// one message: positions not x y z per vertex (a multiple of 3 floats), indices not three per
/// triangle, no triangles, more vertices than uint32 indices reach, more bytes than one
/// message carries, a NaN or infinite coordinate, an index past the vertices.
absl::Status CheckMesh(std::span<const float> positions_xyz, std::span<const uint32_t> indices);

/// The id the server gives a raw-triangle upload of these arrays (Client::UploadMesh),
/// computed here: the canonical manifest (server/core/util/scene_id.h) with an empty main file
/// and the two files the server stores, indices.u32 and positions.f32, each the arrays'
/// little-endian bytes. Not the id of an OBJ or glTF file of the same triangles: that one
/// hashes the file. Errors as CheckMesh.
absl::StatusOr<std::string> RawSceneIdOf(std::span<const float> positions_xyz, std::span<const uint32_t> indices);

/// A mesh's two arrays as the wire takes them: x y z per vertex, three indices per triangle.
struct MeshArrays {
  std::vector<float> positions_xyz;
  std::vector<uint32_t> indices;
};

/// Positions from a .npy file (format versions 1.0, 2.0 and 3.0): dtype '<f4', shape (N, 3),
/// C order. INVALID_ARGUMENT naming the file and the fault for anything else: a bad magic or
/// version, a header that is not numpy's dict or runs past the file, another dtype or shape,
/// fortran_order True, a shape whose size overflows, data shorter or longer than the shape.
absl::StatusOr<std::vector<float>> ReadNpyPositions(const std::string& path);
/// Indices from a .npy file: shape (M, 3), C order, dtype '<u4' or '<i4', or '<i8' or '<u8'
/// converted (each value checked to be 0 .. 2^32 - 1). Errors as ReadNpyPositions, and a
/// negative or too large index named by its triangle.
absl::StatusOr<std::vector<uint32_t>> ReadNpyIndices(const std::string& path);
/// Both arrays from a pair of files: .npy files, or with `raw` the wire's own bytes (positions
/// little-endian float32 x y z, indices little-endian uint32 triples: sizes multiples of 12).
/// The arrays are read, not checked as a mesh (CheckMesh does that).
absl::StatusOr<MeshArrays> ReadMeshFiles(const std::string& positions_path, const std::string& indices_path, bool raw);

}  // namespace srdh::client
