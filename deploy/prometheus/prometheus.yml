# Scrape every stage's /metrics (addresses as in deploy/*/*.toml), from the fleet machine.
# Stages off loopback want the bearer token of their `metrics_token_file`: the same token, in
# /etc/prometheus/lidar-ins.token here (deploy/README.md). Routers and the simulated vehicle
# serve no metrics of their own and are not scraped.
global:
  scrape_interval: 5s
scrape_configs:
  - job_name: lidar-ins-vehicle
    authorization:
      type: Bearer
      credentials_file: /etc/prometheus/lidar-ins.token
    static_configs:
      - targets: ["10.10.0.1:9101", "10.10.0.1:9103"]   # extractor, propagator
        labels: { vehicle: car1, computer: a }
      - targets: ["10.10.0.2:9102"]                      # fusion
        labels: { vehicle: car1, computer: b }
  - job_name: lidar-ins-fleet
    authorization:
      type: Bearer
      credentials_file: /etc/prometheus/lidar-ins.token
    static_configs:
      - targets: ["127.0.0.1:9200"]
