// The Prometheus text endpoint (--metrics-listen): the same figures as GetStats, made at
// scrape time from the same counters, so the query path pays nothing extra.
#pragma once

#include <prometheus/collectable.h>

#include "service/srdh_service.h"

namespace srdh::service {

class StatsCollectable : public prometheus::Collectable {
 public:
  explicit StatsCollectable(const SrdhService& service, const SceneStore& store) : service_(service), store_(store) {}
  std::vector<prometheus::MetricFamily> Collect() const override;

 private:
  const SrdhService& service_;
  const SceneStore& store_;
};

}  // namespace srdh::service
