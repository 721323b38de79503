#include "drjit_pool.h"

#include <dlfcn.h>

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
  void* lib = ::dlopen(library.c_str(), RTLD_NOW | RTLD_NOLOAD);
  if (!lib) throw std::invalid_argument(absl::StrCat("pool: ", library, " is not loaded in this process (import drjit first)"));
  auto submit = reinterpret_cast<SubmitFn>(::dlsym(lib, "task_submit_dep"));
  auto wait = reinterpret_cast<WaitFn>(::dlsym(lib, "task_wait_and_release"));
  if (!submit || !wait) {
    ::dlclose(lib);
    throw std::invalid_argument(absl::StrCat("pool: ", library, " has no task_submit_dep or task_wait_and_release (not nanothread)"));
  }
  // The handle stays open: the library is drjit's and stays loaded while drjit is imported.
  return [submit, wait](size_t tasks, const std::function<void(size_t)>& body) {
    Work w{&body, {}, {}};
    // The caller waits inside the pool, running units itself (nanothread's task_wait).
    Task* t = submit(nullptr, nullptr, 0, static_cast<uint32_t>(tasks), &RunUnit, &w, 0, &KeepPayload, 0, 0);
    if (t) wait(t);
    if (w.error) std::rethrow_exception(w.error);
  };
}

}  // namespace srdh
