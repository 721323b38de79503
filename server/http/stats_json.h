// /api/stats: the statistics report (engine/stats_report.h) as JSON, written as protobuf's
// JSON mapping writes GetStatsResponse (proto field names, every primitive field printed,
// 64-bit integers as strings, enums by name), so that the dashboard and scripts read the same
// document GetStats' JSON would be. rpc_test checks that against protobuf's own printer.
#pragma once

#include <string>

#include "engine/stats_report.h"

namespace srdh::service {

std::string StatsJson(const StatsReport& report);

}  // namespace srdh::service
