// A hostile local client for local_transport_test, run as another user: it tries to take over
// a victim's shared-memory region the ways that once worked, and prints what happened, one
// "step=result" line each, for the test to check.
//
//   shm_attacker TARGET VICTIM_PID VICTIM_FD SIZE
#include <fcntl.h>
#include <sys/mman.h>
#include <unistd.h>

#include <cerrno>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>

#include "client/client.h"
#include "client/shm.h"

namespace {

void Report(const char* step, const std::string& result) { std::printf("%s=%s\n", step, result.c_str()); }

std::string Code(const grpc::Status& s) { return std::to_string(static_cast<int>(s.error_code())) + ":" + s.error_message(); }

}  // namespace

int main(int argc, char** argv) {
  if (argc != 5) {
    std::fprintf(stderr, "usage: shm_attacker TARGET VICTIM_PID VICTIM_FD SIZE\n");
    return 2;
  }
  const std::string target = argv[1], victim = std::string("/proc/") + argv[2] + "/fd/" + argv[3];
  const uint64_t size = std::strtoull(argv[4], nullptr, 10);
  // 1. The victim's memfd opened directly: the kernel's own rule.
  int fd = ::open(victim.c_str(), O_RDWR | O_CLOEXEC);
  Report("open", fd >= 0 ? "ok" : std::strerror(errno));
  srdh::client::Client c(target);
  // 2. The server asked to open it by pid and descriptor number.
  {
    grpc::ClientContext ctx;
    ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(20));
    auto stream = c.stub().RegisterRegion(&ctx);
    srdh::v1::RegisterRegionRequest req;
    req.set_pid(static_cast<uint32_t>(std::atoi(argv[2])));
    req.set_fd(std::atoi(argv[3]));
    req.set_size(size);
    srdh::v1::RegisterRegionResponse resp;
    bool answered = stream->Write(req) && stream->Read(&resp);
    stream->WritesDone();
    grpc::Status s = stream->Finish();
    Report("named", answered && !resp.region_id().empty() ? "registered " + resp.region_id() : Code(s));
  }
  // 3. Its own memfd handed over the handoff socket, as a client of the server's user would.
  {
    int own = ::memfd_create("attacker", MFD_CLOEXEC | MFD_ALLOW_SEALING);
    (void)!::ftruncate(own, static_cast<off_t>(size));
    ::fcntl(own, F_ADD_SEALS, F_SEAL_SHRINK | F_SEAL_GROW);
    grpc::ClientContext ctx;
    ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(20));
    auto stream = c.stub().RegisterRegion(&ctx);
    srdh::v1::RegisterRegionRequest req;
    req.set_size(size);
    srdh::v1::RegisterRegionResponse offer;
    if (stream->Write(req) && stream->Read(&offer)) {
      absl::Status h = srdh::client::HandOverMemfd(offer.handoff_socket(), offer.handoff_nonce(), own);
      Report("handoff", h.ok() ? "ok" : std::string(h.message()));
    } else {
      Report("handoff", "no offer");
    }
    ctx.TryCancel();
    (void)stream->Finish();
  }
  return 0;
}
