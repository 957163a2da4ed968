# Prometheus scrape config for BLURR serve (design.md section 8).
#
#   prometheus --config.file=deploy/prometheus/prometheus.yml --storage.tsdb.path=/var/lib/prometheus/blurr
#   promtool check config deploy/prometheus/prometheus.yml
#
# blurr-server serves /metrics on --metrics_listen (default 127.0.0.1:9464). Every series gets
# job="blurr-serve" and instance="HOST:PORT" from this file; the Grafana dashboard filters on both.
global:
  # The Act histograms move fast under load; 5 s keeps $__rate_interval (4 x scrape interval) at
  # 20 s. Set Grafana's datasource "timeInterval" to the same value.
  scrape_interval: 5s
  scrape_timeout: 4s
  evaluation_interval: 5s

# Recording rules: fleet p50/p99 and error ratio over 1 m, for alerts and long time ranges.
# The path is relative to this file.
rule_files:
  - rules.yml

scrape_configs:
  - job_name: blurr-serve
    metrics_path: /metrics
    # Several replicas (one server process per GPU, or several hosts behind the episode-routing
    # proxy of design.md section 11): list every server's --metrics_listen address below. Each
    # becomes its own `instance`; the dashboard sums the latency histograms and rates over all of
    # them and shows gauges per instance (its instance variable picks a subset). blurr-server binds
    # its metrics to loopback by default: for a Prometheus on another host, start each server with
    # --metrics_listen <host IP>:9464 (or 0.0.0.0:9464) and firewall the port. For a fleet that
    # changes, replace static_configs with file_sd_configs (a target list Prometheus re-reads when
    # it changes) or kubernetes_sd_configs (role: pod); keep job_name, the dashboard filters on it.
    static_configs:
      - targets:
          - 127.0.0.1:9464
        # - gpu-host-1:9464
        # - gpu-host-2:9464
