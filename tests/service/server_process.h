// A real srdh-server process on an ephemeral loopback port, for tests.
#pragma once

#include <gtest/gtest.h>
#include <signal.h>
#include <sys/prctl.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <string>
#include <thread>
#include <vector>

namespace srdh::testing {

class ServerProcess {
 public:
  /// Starts srdh-server ($SRDH_SERVER_BIN) on 127.0.0.1:0 with `data_dir` and extra flags,
  /// and waits until it listens.
  /// `files`: where its port and log files go (default: beside the data directory), for
  /// replicas that share one data directory.
  ServerProcess(std::string data_dir, std::vector<std::string> flags = {}, std::string files = "")
      : data_dir_(std::move(data_dir)), flags_(std::move(flags)), files_(files.empty() ? data_dir_ : std::move(files)) {
    Start();
  }
  ~ServerProcess() { Stop(SIGTERM); }

  void Start() {
    const char* bin = std::getenv("SRDH_SERVER_BIN");
    ASSERT_TRUE(bin) << "SRDH_SERVER_BIN not set (run through ctest)";
    port_file_ = files_ + ".port";
    std::filesystem::remove(port_file_);
    log_ = files_ + ".log";
    std::vector<std::string> args = {bin, "--listen", "127.0.0.1:0", "--data-dir", data_dir_, "--port-file", port_file_};
    args.insert(args.end(), flags_.begin(), flags_.end());
    pid_ = fork();
    if (pid_ == 0) {
      // The server dies with its test, even one that crashed before its destructor ran.
      prctl(PR_SET_PDEATHSIG, SIGKILL);
      FILE* f = std::freopen(log_.c_str(), "a", stderr);
      (void)f;
      std::vector<char*> argv;
      for (auto& a : args) argv.push_back(a.data());
      argv.push_back(nullptr);
      execv(argv[0], argv.data());
      _exit(127);
    }
    for (int i = 0; i < 600 && !std::filesystem::exists(port_file_); ++i) std::this_thread::sleep_for(std::chrono::milliseconds(50));
    ASSERT_TRUE(std::filesystem::exists(port_file_)) << "server did not start; log:\n" << Log();
    std::ifstream(port_file_) >> port_;
  }

  /// Sends `sig` and waits for the exit; returns the exit status (or -signal).
  int Stop(int sig) {
    if (pid_ <= 0) return 0;
    kill(pid_, sig);
    int status = 0;
    // A server that has not exited 20 s after SIGTERM is killed, so that no test waits on it.
    for (int i = 0; i < 400 && waitpid(pid_, &status, WNOHANG) == 0; ++i) std::this_thread::sleep_for(std::chrono::milliseconds(50));
    if (waitpid(pid_, &status, WNOHANG) == 0) {
      ADD_FAILURE() << "srdh-server (pid " << pid_ << ") did not exit 20 s after signal " << sig << "; killed";
      kill(pid_, SIGKILL);
      waitpid(pid_, &status, 0);
    }
    pid_ = -1;
    return WIFEXITED(status) ? WEXITSTATUS(status) : -WTERMSIG(status);
  }
  int Restart() {
    int rc = Stop(SIGTERM);
    Start();
    return rc;
  }

  std::string Address() const { return "127.0.0.1:" + std::to_string(port_); }
  int port() const { return port_; }
  pid_t pid() const { return pid_; }
  std::string Log() const {
    std::ifstream in(log_);
    return std::string(std::istreambuf_iterator<char>(in), {});
  }

 private:
  std::string data_dir_;
  std::vector<std::string> flags_;
  std::string files_, port_file_, log_;
  pid_t pid_ = -1;
  int port_ = 0;
};

}  // namespace srdh::testing
