# Scrapes the reward server of the compose stack (server/src/metrics.rs lists the metrics).
global:
  scrape_interval: 5s
scrape_configs:
  - job_name: a2r-server
    static_configs:
      - targets: ["server:9464"]
