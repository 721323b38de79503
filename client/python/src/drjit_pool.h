// Dr.Jit's thread pool (nanothread) from the engine's side: a LocalTracer's ParallelFor on it, so
// that a renderer's calls run on the threads that ran its last kernel (awake, and otherwise
// spinning for work beside the engine's), and a way to park those threads asleep while a call
// waits on another process.
#pragma once

#include <memory>
#include <string>

#include "client/local_tracer.h"

namespace srdh {

/// The default pool of the nanothread library at `library` (the libnanothread.so that drjit
/// loaded: its C API, task_submit_dep and task_wait_and_release), found among the libraries
/// this process has loaded, never loaded here. std::invalid_argument naming the library when
/// it is not loaded or lacks the API.
ParallelFor NanothreadPool(const std::string& library);

/// While it lives, every worker of that pool is asleep in a task of its own, so that a worker
/// done with the last kernel does not spin for work (nanothread spins some milliseconds before
/// it sleeps) on cores that another process (srdh-server, answering this one) needs. Released
/// (or destroyed), the workers return to the pool. Kernels submitted meanwhile wait for it, so
/// it is held only around a call that waits.
class PoolPark {
 public:
  explicit PoolPark(const std::string& library);
  ~PoolPark();
  PoolPark(const PoolPark&) = delete;
  PoolPark& operator=(const PoolPark&) = delete;
  void Release();

  struct State;

 private:
  std::unique_ptr<State> state_;
};

}  // namespace srdh
