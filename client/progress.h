// The progress bar that srdh and srdh-render draw on a terminal.
#pragma once

#include <cstdio>
#include <string>

namespace srdh::client {

/// Redraws one line: "\r<label> [#####.....] 42% <suffix>"; ends it with a newline at 100%
/// when `finish` is set. Callers draw only when the stream is a terminal.
inline void DrawProgressBar(std::FILE* out, const std::string& label, double fraction, const std::string& suffix = "",
                            bool finish = true) {
  fraction = fraction < 0 ? 0 : fraction > 1 ? 1 : fraction;
  int filled = static_cast<int>(fraction * 30);
  std::fprintf(out, "\r%s%s[%-30s] %3.0f%% %s", label.c_str(), label.empty() ? "" : " ", std::string(filled, '#').c_str(),
               100 * fraction, suffix.c_str());
  if (finish && fraction >= 1) std::fprintf(out, "\n");
  std::fflush(out);
}

}  // namespace srdh::client
