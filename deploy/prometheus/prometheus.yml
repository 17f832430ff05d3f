# Prometheus for compose.yaml: scrapes the coordinator's /metrics (no token needed: counts
# only, see docs/SERVICE-CONTRACT.md). The coordinator's gauges (jobs by state, live workers)
# are read from the job store at scrape time, so a 5 s interval costs one small query each.
global:
  scrape_interval: 5s
  evaluation_interval: 5s
scrape_configs:
  - job_name: pushgen-coordinator
    metrics_path: /metrics
    static_configs:
      - targets: ["coordinator:7071"]
