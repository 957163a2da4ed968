# Recording rules of BLURR serve, loaded by prometheus.yml (rule_files). Names follow Prometheus's
# level:metric:operations convention; each keeps `job` so several deployments can share one
# Prometheus. The dashboard queries the raw series (so it works without these rules); the rules are
# for alerts and for long time ranges, where re-reading every bucket is slow.
#
#   promtool check rules deploy/prometheus/rules.yml
groups:
  - name: blurr-serve
    rules:
      # Server time of an Act (receipt to reply) by inference preset, summed over replicas.
      - record: job_preset:blurr_act_duration_seconds:p50_rate1m
        expr: histogram_quantile(0.5, sum by (job, preset, le) (rate(blurr_act_duration_seconds_bucket[1m])))
      - record: job_preset:blurr_act_duration_seconds:p99_rate1m
        expr: histogram_quantile(0.99, sum by (job, preset, le) (rate(blurr_act_duration_seconds_bucket[1m])))
      # Where an Act's time goes: queue|preprocess|vision|prefix|denoise|postprocess.
      - record: job_stage:blurr_act_stage_duration_seconds:p99_rate1m
        expr: histogram_quantile(0.99, sum by (job, stage, le) (rate(blurr_act_stage_duration_seconds_bucket[1m])))
      - record: job:blurr_acts:rate1m
        expr: sum by (job) (rate(blurr_act_duration_seconds_count[1m]))
      # Per device (one engine per GPU: `device` = cuda:0, cuda:1, ...), to spot an unbalanced or
      # unwell GPU: Act/s, p99 latency and queued requests of each device, over replicas.
      - record: job_device:blurr_acts:rate1m
        expr: sum by (job, device) (rate(blurr_act_duration_seconds_count[1m]))
      - record: job_device:blurr_act_duration_seconds:p99_rate1m
        expr: histogram_quantile(0.99, sum by (job, device, le) (rate(blurr_act_duration_seconds_bucket[1m])))
      - record: job_device:blurr_queue_depth:max
        expr: max by (job, device) (blurr_queue_depth)
      # Fraction of calls (BatchAct items and StreamAct messages count one each) that were not OK.
      - record: job:blurr_requests_errors:ratio_rate1m
        expr: |
          sum by (job) (rate(blurr_requests_total{code!="OK"}[1m]))
            /
          sum by (job) (rate(blurr_requests_total[1m]))
      - record: job:blurr_model_flops:gflops_rate1m
        expr: sum by (job) (rate(blurr_model_flops_total[1m])) / 1e9
