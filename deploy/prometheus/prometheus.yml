# Prometheus for the LAP stack (the compose `observe` profile): both services' /metrics on the stack's
# network, every 5 s. planner-svc serves its endpoint where `metrics_listen` says (config/planner.json),
# switcher-svc on its admin endpoint (config/switcher.json, `admin.listen`).
global:
  scrape_interval: 5s
  scrape_timeout: 4s
scrape_configs:
  - job_name: planner
    static_configs:
      - targets: ["planner:9464"]
  - job_name: switcher
    static_configs:
      - targets: ["switcher:8090"]
