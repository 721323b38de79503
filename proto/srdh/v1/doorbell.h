// The control block of a shared-memory doorbell (srdh.v1 DoorbellBind): the wire format both
// sides of a region read and write, like srdh.proto's messages. Little-endian, at a 64-aligned
// offset of a registered region, kDoorbellBytes long. docs/clients.md ("Shared memory") walks
// through one batch.
//
// One batch at a time:
//   client: write the rays (and leave room for the answers) elsewhere in the region; fill
//           rays_offset, ray_count, answers_offset and batch; then store ring + 1 (release)
//           and FUTEX_WAKE `ring`.
//   server: sees ring change (FUTEX_WAIT on it), copies the four fields once, answers the
//           batch as Occluded answers the bound request, writes code, payload_size and the
//           payload, then stores done = ring (release) and FUTEX_WAKE `done`.
//   client: waits until done == its ring value (spinning briefly, then FUTEX_WAIT on `done`),
//           then reads code and the payload: code 0, a serialized OccludedResponse (its
//           `occluded` empty: the answers are at answers_offset); else the error's message.
// `closed` becomes 1 when the server stops serving the block (the region's stream ended, or
// shutdown); a waiting client is woken and reports UNAVAILABLE. The server treats every field
// as hostile: it reads each once and checks the ranges as it checks OccludedRequest.shm.
#pragma once

#include <cstddef>
#include <cstdint>

namespace srdh::v1::doorbell {

inline constexpr uint64_t kDoorbellBytes = 4096;

struct Block {
  uint32_t ring;             // 0: the client's batch counter (futex word)
  uint32_t done;             // 4: the ring value last answered (futex word)
  uint32_t closed;           // 8: 1 once the server no longer serves this block
  uint32_t payload_size;     // 12: bytes of `payload` the answer fills
  int32_t code;              // 16: google.rpc.Code of the answer, 0 for OK
  uint32_t reserved0;        // 20
  uint64_t rays_offset;      // 24: bytes from the region's start to the first 32-byte ray
  uint64_t ray_count;        // 32
  uint64_t answers_offset;   // 40: where the (ray_count + 7) / 8 answer bytes go
  uint64_t batch;            // 48: echoed in the response
  uint64_t reserved1;        // 56
  unsigned char payload[kDoorbellBytes - 64];  // 64: the answer (see above)
};

static_assert(sizeof(Block) == kDoorbellBytes);
static_assert(offsetof(Block, ring) == 0 && offsetof(Block, done) == 4 && offsetof(Block, closed) == 8);
static_assert(offsetof(Block, rays_offset) == 24 && offsetof(Block, batch) == 48 && offsetof(Block, payload) == 64);

}  // namespace srdh::v1::doorbell
