#include "http/http_wire.h"

#include <zlib.h>

#include <algorithm>
#include <cstdlib>
#include <cstring>
#include <optional>
#include <vector>

#include "absl/strings/str_cat.h"

namespace srdh::service {
namespace http_wire {

char LowerChar(char c) { return c >= 'A' && c <= 'Z' ? static_cast<char>(c - 'A' + 'a') : c; }

std::string Lower(std::string_view s) {
  std::string out(s);
  for (char& c : out) c = LowerChar(c);
  return out;
}

std::string_view Trim(std::string_view s) {
  while (!s.empty() && (s.front() == ' ' || s.front() == '\t')) s.remove_prefix(1);
  while (!s.empty() && (s.back() == ' ' || s.back() == '\t')) s.remove_suffix(1);
  return s;
}

/// A character of an RFC 9110 token (method and header names).
bool IsTokenChar(char c) {
  if ((c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9')) return true;
  return std::strchr("!#$%&'*+-.^_`|~", c) != nullptr && c != '\0';
}

bool IsToken(std::string_view s) { return !s.empty() && std::all_of(s.begin(), s.end(), IsTokenChar); }

int HexValue(char c) {
  if (c >= '0' && c <= '9') return c - '0';
  c = LowerChar(c);
  if (c >= 'a' && c <= 'f') return c - 'a' + 10;
  return -1;
}

std::string PercentDecode(std::string_view s) {
  std::string out;
  out.reserve(s.size());
  for (size_t i = 0; i < s.size(); ++i) {
    if (s[i] == '+') {
      out += ' ';
    } else if (s[i] == '%' && i + 2 < s.size() && HexValue(s[i + 1]) >= 0 && HexValue(s[i + 2]) >= 0) {
      out += static_cast<char>(HexValue(s[i + 1]) * 16 + HexValue(s[i + 2]));
      i += 2;
    } else {
      out += s[i];
    }
  }
  return out;
}

/// Whether a comma-separated header value (Connection) holds `token`, case-insensitively.
bool HasToken(std::string_view list, std::string_view token) {
  while (!list.empty()) {
    size_t comma = list.find(',');
    std::string_view item = Trim(list.substr(0, comma));
    if (Lower(item) == token) return true;
    if (comma == std::string_view::npos) break;
    list.remove_prefix(comma + 1);
  }
  return false;
}

/// Whether an Accept-Encoding value accepts gzip (with a q-value above 0, when it has one).
bool AcceptsGzip(std::string_view list) {
  while (!list.empty()) {
    size_t comma = list.find(',');
    std::string_view item = list.substr(0, comma);
    size_t semi = item.find(';');
    std::string name = Lower(Trim(item.substr(0, semi)));
    if (name == "gzip" || name == "x-gzip") {
      if (semi == std::string_view::npos) return true;
      std::string params = Lower(item.substr(semi + 1));
      size_t q = params.find("q=");
      return q == std::string::npos || std::strtod(params.c_str() + q + 2, nullptr) > 0;
    }
    if (comma == std::string_view::npos) break;
    list.remove_prefix(comma + 1);
  }
  return false;
}

std::optional<std::string> Gzip(const std::string& in) {
  z_stream z{};
  if (deflateInit2(&z, Z_DEFAULT_COMPRESSION, Z_DEFLATED, 15 + 16, 8, Z_DEFAULT_STRATEGY) != Z_OK) return std::nullopt;
  std::string out(deflateBound(&z, in.size()), '\0');
  z.next_in = reinterpret_cast<Bytef*>(const_cast<char*>(in.data()));
  z.avail_in = static_cast<uInt>(in.size());
  z.next_out = reinterpret_cast<Bytef*>(out.data());
  z.avail_out = static_cast<uInt>(out.size());
  int rc = deflate(&z, Z_FINISH);
  out.resize(z.total_out);
  deflateEnd(&z);
  if (rc != Z_STREAM_END) return std::nullopt;
  return out;
}

const char* Reason(int status) {
  switch (status) {
    case 200: return "OK";
    case 400: return "Bad Request";
    case 401: return "Unauthorized";
    case 403: return "Forbidden";
    case 404: return "Not Found";
    case 405: return "Method Not Allowed";
    case 411: return "Length Required";
    case 413: return "Content Too Large";
    case 414: return "URI Too Long";
    case 431: return "Request Header Fields Too Large";
    case 500: return "Internal Server Error";
    case 501: return "Not Implemented";
    case 503: return "Service Unavailable";
    case 505: return "HTTP Version Not Supported";
    default: return status < 400 ? "OK" : status < 500 ? "Client Error" : "Server Error";
  }
}

/// The bytes of a response (without the body when `req` is a HEAD). `req` is null for the
/// answers the loop gives itself to heads that do not parse.
std::string Serialize(const HttpRequest* req, HttpResponse& res, bool close, double keep_alive_s) {
  std::string body = std::move(res.body);
  bool gzipped = false, vary = false;
  if (req && body.size() >= 1024 && res.status == 200) {
    vary = true;
    if (AcceptsGzip(req->Header("accept-encoding"))) {
      std::optional<std::string> z = Gzip(body);
      if (z && z->size() < body.size()) {
        body = std::move(*z);
        gzipped = true;
      }
    }
  }
  std::string out = absl::StrCat("HTTP/1.1 ", res.status, " ", Reason(res.status), "\r\n");
  if (!res.content_type.empty()) absl::StrAppend(&out, "Content-Type: ", res.content_type, "\r\n");
  absl::StrAppend(&out, "Content-Length: ", body.size(), "\r\n");
  if (gzipped) out += "Content-Encoding: gzip\r\n";
  if (vary) out += "Vary: Accept-Encoding\r\n";
  for (const auto& [name, value] : res.headers) absl::StrAppend(&out, name, ": ", value, "\r\n");
  if (close) {
    out += "Connection: close\r\n";
  } else {
    if (req && req->minor_version == 0) out += "Connection: keep-alive\r\n";
    absl::StrAppend(&out, "Keep-Alive: timeout=", static_cast<int>(keep_alive_s), "\r\n");
  }
  out += "\r\n";
  if (!(req && req->method == "HEAD")) out += body;
  return out;
}

/// Where a request head ends in `buf` (the index after its empty line), searching from
/// `*scan`; npos when it has not ended yet, with `*scan` moved to where the next search starts.
size_t FindHeadEnd(const std::string& buf, size_t* scan) {
  for (size_t i = *scan; i < buf.size(); ++i) {
    if (buf[i] != '\n') continue;
    if (i + 1 < buf.size() && buf[i + 1] == '\n') return i + 2;
    if (i + 2 < buf.size() && buf[i + 1] == '\r' && buf[i + 2] == '\n') return i + 3;
  }
  *scan = buf.size() >= 2 ? buf.size() - 2 : 0;
  return std::string::npos;
}

/// Parses a complete head (ending in its empty line); 0 when it parsed, else the status to
/// answer.
int ParseHead(std::string_view head, HttpRequest* req) {
  std::vector<std::string_view> lines;
  while (!head.empty()) {
    size_t nl = head.find('\n');
    std::string_view line = head.substr(0, nl);
    if (!line.empty() && line.back() == '\r') line.remove_suffix(1);
    if (line.empty()) break;
    lines.push_back(line);
    if (nl == std::string_view::npos) break;
    head.remove_prefix(nl + 1);
  }
  if (lines.empty()) return 400;
  constexpr size_t kMaxHeaders = 100;
  if (lines.size() > kMaxHeaders + 1) return 431;
  std::string_view rl = lines[0];
  size_t sp1 = rl.find(' '), sp2 = rl.rfind(' ');
  if (sp1 == std::string_view::npos || sp1 == sp2) return 400;
  std::string_view method = rl.substr(0, sp1), target = rl.substr(sp1 + 1, sp2 - sp1 - 1), version = rl.substr(sp2 + 1);
  if (!IsToken(method) || target.empty()) return 400;
  for (char c : target)
    if (static_cast<unsigned char>(c) <= ' ' || c == 0x7f) return 400;
  if (version.size() != 8 || version.substr(0, 5) != "HTTP/" || version[6] != '.') return 400;
  if (version[5] != '1' || (version[7] != '0' && version[7] != '1')) return 505;
  req->method = std::string(method);
  req->minor_version = version[7] - '0';
  // The absolute form (a proxy's): the path is what follows the authority.
  for (std::string_view scheme : {"http://", "https://"}) {
    if (target.size() > scheme.size() && Lower(target.substr(0, scheme.size())) == scheme) {
      size_t slash = target.find('/', scheme.size());
      target = slash == std::string_view::npos ? std::string_view("/") : target.substr(slash);
      break;
    }
  }
  size_t q = target.find('?');
  req->path = std::string(target.substr(0, q));
  req->query = q == std::string_view::npos ? "" : std::string(target.substr(q + 1));
  bool have_length = false, chunked = false;
  for (size_t i = 1; i < lines.size(); ++i) {
    std::string_view line = lines[i];
    if (line.front() == ' ' || line.front() == '\t') return 400;  // obsolete line folding
    size_t colon = line.find(':');
    if (colon == std::string_view::npos || !IsToken(line.substr(0, colon))) return 400;
    std::string_view value = Trim(line.substr(colon + 1));
    for (char c : value)
      if ((static_cast<unsigned char>(c) < ' ' && c != '\t') || c == 0x7f) return 400;
    std::string name = Lower(line.substr(0, colon));
    if (name == "content-length") {
      if (value.empty() || value.size() > 19 || !std::all_of(value.begin(), value.end(), [](char c) { return c >= '0' && c <= '9'; }))
        return 400;
      uint64_t n = std::strtoull(std::string(value).c_str(), nullptr, 10);
      if (have_length && n != req->content_length) return 400;
      have_length = true;
      req->content_length = n;
    } else if (name == "transfer-encoding") {
      chunked = true;
    }
    req->headers.emplace_back(std::move(name), std::string(value));
  }
  req->has_body = chunked || req->content_length > 0;
  return 0;
}


}  // namespace http_wire

using http_wire::PercentDecode;

std::string HttpRequest::Header(std::string_view lower_name) const {
  for (const auto& [name, value] : headers)
    if (name == lower_name) return value;
  return "";
}

std::optional<std::string> HttpRequest::Param(std::string_view name) const {
  std::string_view q = query;
  while (!q.empty()) {
    size_t amp = q.find('&');
    std::string_view item = q.substr(0, amp);
    size_t eq = item.find('=');
    if (PercentDecode(item.substr(0, eq)) == name) return eq == std::string_view::npos ? "" : PercentDecode(item.substr(eq + 1));
    if (amp == std::string_view::npos) break;
    q.remove_prefix(amp + 1);
  }
  return std::nullopt;
}


}  // namespace srdh::service
