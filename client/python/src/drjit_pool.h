// Dr.Jit's thread pool as a LocalTracer's ParallelFor: a renderer's calls run on the threads
// that ran its last kernel, which are awake and waiting for work, instead of beside them.
#pragma once

#include <string>

#include "client/local_tracer.h"

namespace srdh {

/// The default pool of the nanothread library at `library` (the libnanothread.so that drjit
/// loaded: its C API, task_submit_dep and task_wait_and_release), found among the libraries
/// this process has loaded, never loaded here. std::invalid_argument naming the library when
/// it is not loaded or lacks the API.
ParallelFor NanothreadPool(const std::string& library);

}  // namespace srdh
