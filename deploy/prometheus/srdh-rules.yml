# Recording rules for the Grafana dashboard (deploy/grafana/srdh.json) and alerts.
# `promtool check rules deploy/prometheus/srdh-rules.yml` checks them (tests/prometheus/).
groups:
  - name: srdh-recording
    rules:
      - record: srdh:rays_per_second:rate1m
        expr: sum by (scene, tree) (rate(srdh_rays_total[1m]))
      - record: srdh:steps_per_ray:rate5m
        expr: sum by (scene, tree) (rate(srdh_traversal_steps_total[5m])) / sum by (scene, tree) (rate(srdh_counted_rays_total[5m]))
      - record: srdh:occluded_ratio:rate5m
        expr: sum by (scene, tree) (rate(srdh_occluded_rays_total[5m])) / sum by (scene, tree) (rate(srdh_rays_total[5m]))
      - record: srdh:ray_set_growth:ratio
        expr: srdh_ray_set_added_since_rebuild_rays / clamp_min(srdh_ray_set_rays, 1)
  - name: srdh-alerts
    rules:
      - alert: SrdhNotAnsweringAfterRebuild
        # A rebuild has published an SRDH tree, yet TREE_AUTO keeps answering with another
        # one: the SRDH tree measured slower than it on the ray set (srdh stats says why).
        expr: srdh_auto_tree{tree="srdh"} == 0 and on (scene) srdh_tree_version > 1
        for: 30m
        labels:
          severity: info
        annotations:
          summary: "scene {{ $labels.scene }}: TREE_AUTO does not answer with the SRDH tree after a rebuild"
      - alert: SrdhBatchLatencyHigh
        expr: srdh_batch_latency_seconds{quantile="0.99", batch_rays="+Inf"} > 0.25
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "scene {{ $labels.scene }}, tree {{ $labels.tree }}: p99 batch latency {{ $value }} s"
      - alert: SrdhRaySetStale
        # Many rays came in since the serving tree was built and no rebuild runs: the tree
        # was trained on another view than the one being rendered.
        expr: srdh:ray_set_growth:ratio > 0.5 and on (scene) srdh_rebuild_running == 0
        for: 30m
        labels:
          severity: warning
        annotations:
          summary: "scene {{ $labels.scene }}: half the ray set is newer than its tree and no rebuild runs"
      - alert: SrdhRebuildsFailing
        expr: increase(srdh_rebuilds_total{phase="PHASE_FAILED"}[1h]) > 0
        labels:
          severity: warning
        annotations:
          summary: "scene {{ $labels.scene }}: a rebuild failed in the last hour (srdh stats shows its error)"
