// The Prometheus text at /metrics (--metrics-listen): the same figures as GetStats, formatted
// from the same statistics report (engine/stats_report.h) at scrape time, so the query path
// pays nothing extra.
#pragma once

#include <prometheus/metric_family.h>

#include <vector>

#include "engine/stats_report.h"

namespace srdh::service {

/// Every srdh_* family, from `report`.
std::vector<prometheus::MetricFamily> MetricFamilies(const StatsReport& report);

}  // namespace srdh::service
