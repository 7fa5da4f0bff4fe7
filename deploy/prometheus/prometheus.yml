# Scrape every stage's /metrics (addresses as in deploy/*/*.toml).
global:
  scrape_interval: 5s
scrape_configs:
  - job_name: lidar-ins-vehicle
    static_configs:
      - targets: ["10.10.0.1:9101", "10.10.0.1:9104"]
        labels: { vehicle: car1, computer: a }
      - targets: ["10.10.0.2:9100", "10.10.0.2:9102", "10.10.0.2:9103"]
        labels: { vehicle: car1, computer: b }
  - job_name: lidar-ins-fleet
    static_configs:
      - targets: ["10.10.0.100:9200", "10.10.0.100:9300"]
