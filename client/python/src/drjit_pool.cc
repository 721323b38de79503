#include "drjit_pool.h"

#include <dlfcn.h>

#include <condition_variable>
#include <cstdint>
#include <exception>
#include <functional>
#include <mutex>
#include <stdexcept>

#include "absl/strings/str_cat.h"

namespace srdh {
namespace {

// nanothread's C API (include/nanothread/nanothread.h), declared by hand: the library is
// drjit's, found at run time, and nothing of it is linked.
struct Task;
using SubmitFn = Task* (*)(void* pool, const Task* const* parent, uint32_t parent_count, uint32_t size, void (*func)(uint32_t, void*),
                           void* payload, uint32_t payload_size, void (*payload_deleter)(void*), int always_async, int profile);
using WaitFn = void (*)(Task*);
using SizeFn = uint32_t (*)(void* pool);

struct Nanothread {
  SubmitFn submit;
  WaitFn wait;
  SizeFn size;
};

Nanothread Open(const std::string& library) {
  void* lib = ::dlopen(library.c_str(), RTLD_NOW | RTLD_NOLOAD);
  if (!lib) throw std::invalid_argument(absl::StrCat("pool: ", library, " is not loaded in this process (import drjit first)"));
  Nanothread n{reinterpret_cast<SubmitFn>(::dlsym(lib, "task_submit_dep")), reinterpret_cast<WaitFn>(::dlsym(lib, "task_wait_and_release")),
               reinterpret_cast<SizeFn>(::dlsym(lib, "pool_size"))};
  if (!n.submit || !n.wait || !n.size) {
    ::dlclose(lib);
    throw std::invalid_argument(absl::StrCat("pool: ", library, " lacks task_submit_dep, task_wait_and_release or pool_size (not nanothread)"));
  }
  // The handle stays open: the library is drjit's and stays loaded while drjit is imported.
  return n;
}

/// One call's work, read by every work unit through the payload pointer.
struct Work {
  const std::function<void(size_t)>* body;
  std::mutex mu;
  std::exception_ptr error;  // the first a unit threw, rethrown by the caller
};

void RunUnit(uint32_t i, void* payload) {
  Work& w = *static_cast<Work*>(payload);
  try {
    (*w.body)(i);
  } catch (...) {
    std::lock_guard<std::mutex> lock(w.mu);
    if (!w.error) w.error = std::current_exception();
  }
}

// With a deleter, nanothread hands the payload pointer to each unit as it is, uncopied.
void KeepPayload(void*) {}

}  // namespace

ParallelFor NanothreadPool(const std::string& library) {
  const Nanothread nt = Open(library);
  return [nt](size_t tasks, const std::function<void(size_t)>& body) {
    Work w{&body, {}, {}};
    // The caller waits inside the pool, running units itself (nanothread's task_wait).
    Task* t = nt.submit(nullptr, nullptr, 0, static_cast<uint32_t>(tasks), &RunUnit, &w, 0, &KeepPayload, 0, 0);
    if (t) nt.wait(t);
    if (w.error) std::rethrow_exception(w.error);
  };
}

struct PoolPark::State {
  Nanothread nt{};
  Task* task = nullptr;
  std::mutex mu;
  std::condition_variable cv;
  bool released = false;
};

namespace {
void Sleep(uint32_t, void* payload) {
  auto& s = *static_cast<PoolPark::State*>(payload);
  std::unique_lock<std::mutex> lock(s.mu);
  s.cv.wait(lock, [&] { return s.released; });
}
}  // namespace

PoolPark::PoolPark(const std::string& library) : state_(std::make_unique<State>()) {
  state_->nt = Open(library);
  const uint32_t workers = state_->nt.size(nullptr);  // the caller's thread is one of them
  if (workers <= 1) return;
  // Asynchronous: never run on this thread, which must go on to make its call.
  state_->task = state_->nt.submit(nullptr, nullptr, 0, workers - 1, &Sleep, state_.get(), 0, &KeepPayload, 1, 0);
}

PoolPark::~PoolPark() { Release(); }

void PoolPark::Release() {
  if (!state_->task) return;
  {
    std::lock_guard<std::mutex> lock(state_->mu);
    state_->released = true;
  }
  state_->cv.notify_all();
  state_->nt.wait(state_->task);  // a unit not yet started runs here, and returns at once
  state_->task = nullptr;
}

}  // namespace srdh
