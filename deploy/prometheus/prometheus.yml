# Prometheus scraping srdh-server's HTTP side (srdh-server --metrics-listen 127.0.0.1:9464).
# With --auth-tokens, give a query-role token: uncomment `authorization`.
global:
  scrape_interval: 15s
  evaluation_interval: 15s
rule_files:
  - srdh-rules.yml
scrape_configs:
  - job_name: srdh
    metrics_path: /metrics
    static_configs:
      - targets: ["127.0.0.1:9464"]
    # authorization:
    #   type: Bearer
    #   credentials_file: /etc/srdh/query.token
