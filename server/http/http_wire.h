// The HTTP/1.1 wire of the HTTP side's server (http/http_server.h): request heads parsed, and
// responses serialized, with nothing of sockets or TLS. Internal to http/.
#pragma once

#include <cstddef>
#include <string>
#include <string_view>

#include "http/http_server.h"

namespace srdh::service::http_wire {

std::string Lower(std::string_view s);
std::string PercentDecode(std::string_view s);
/// Whether a comma-separated header value (Connection) holds `token`, case-insensitively.
bool HasToken(std::string_view list, std::string_view token);
/// Whether an Accept-Encoding value accepts gzip (with a q-value above 0, when it has one).
bool AcceptsGzip(std::string_view list);
/// The bytes of a response (without the body when `req` is a HEAD). `req` is null for the
/// answers the loop gives itself to heads that do not parse.
std::string Serialize(const HttpRequest* req, HttpResponse& res, bool close, double keep_alive_s);
/// Where a request head ends in `buf` (the index after its empty line), searching from
/// `*scan`; npos when it has not ended yet, with `*scan` moved to where the next search starts.
size_t FindHeadEnd(const std::string& buf, size_t* scan);
/// Parses a complete head (ending in its empty line); 0 when it parsed, else the status to
/// answer.
int ParseHead(std::string_view head, HttpRequest* req);

}  // namespace srdh::service::http_wire
