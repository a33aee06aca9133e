# Unit tests of alerts.yml: `promtool test rules deploy/prometheus/alerts.test.yml`
# (run by tests/prometheus.rs). Series values use promtool's expanding notation:
# 'a+bxN' = a, a+b, ... (N+1 samples, one per `interval`).
rule_files:
  - alerts.yml
evaluation_interval: 1m

tests:
  # Far-pass yield capture: camera "front" at 60 % (below 80 %), "rear" at 95 %, "side" at 50 %
  # but no longer sending frames (its gauge is stale): only "front" alerts, after 15 minutes.
  - interval: 1m
    input_series:
      - series: 'farsight_learner_capture_ratio{job="farsight",instance="car1:8080",camera="front"}'
        values: '0.6x30'
      - series: 'farsight_frames_total{job="farsight",instance="car1:8080",camera="front",mode="adaptive"}'
        values: '0+600x30'
      - series: 'farsight_learner_capture_ratio{job="farsight",instance="car1:8080",camera="rear"}'
        values: '0.95x30'
      - series: 'farsight_frames_total{job="farsight",instance="car1:8080",camera="rear",mode="adaptive"}'
        values: '0+600x30'
      - series: 'farsight_learner_capture_ratio{job="farsight",instance="car1:8080",camera="side"}'
        values: '0.5x30'
      - series: 'farsight_frames_total{job="farsight",instance="car1:8080",camera="side",mode="adaptive"}'
        values: '100x30'
    alert_rule_test:
      - eval_time: 12m # pending, not firing yet
        alertname: FarsightFarYieldCaptureLow
        exp_alerts: []
      - eval_time: 17m
        alertname: FarsightFarYieldCaptureLow
        exp_alerts:
          - exp_labels:
              severity: warning
              job: farsight
              instance: car1:8080
              camera: front
            exp_annotations:
              summary: "The gate captures 60% of the far-pass yield on camera front (car1:8080)"
              description: "farsight_learner_capture_ratio has stayed below 80 % for 15 minutes: the far pass finds detections on frames the gate skips."

  # Latency: per minute 10 frames, 1 of them <= 1 s and 9 in (1 s, 2 s]: p95 ~1.94 s > 1 s.
  - interval: 1m
    input_series:
      - series: 'farsight_frame_duration_seconds_bucket{job="farsight",instance="car1:8080",le="0.6"}'
        values: '0x20'
      - series: 'farsight_frame_duration_seconds_bucket{job="farsight",instance="car1:8080",le="1"}'
        values: '0+1x20'
      - series: 'farsight_frame_duration_seconds_bucket{job="farsight",instance="car1:8080",le="2"}'
        values: '0+10x20'
      - series: 'farsight_frame_duration_seconds_bucket{job="farsight",instance="car1:8080",le="+Inf"}'
        values: '0+10x20'
    promql_expr_test:
      - expr: farsight:frame_duration_seconds:p95_5m
        eval_time: 10m
        exp_samples:
          - labels: 'farsight:frame_duration_seconds:p95_5m{job="farsight",instance="car1:8080"}'
            value: 1.9444444444444444
    alert_rule_test:
      - eval_time: 4m
        alertname: FarsightFrameLatencyOverBudget
        exp_alerts: []
      - eval_time: 10m
        alertname: FarsightFrameLatencyOverBudget
        exp_alerts:
          - exp_labels: {severity: warning, job: farsight, instance: car1:8080}
            exp_annotations:
              summary: "p95 frame time 1.944s on car1:8080 (budget 1 s)"
              description: "The 5-minute p95 of farsight_frame_duration_seconds is over the frame budget."

  # Errors: 10 % INTERNAL on a busy sidecar alerts; 0.1 % on another does not.
  - interval: 1m
    input_series:
      - series: 'farsight_requests_total{job="farsight",instance="car1:8080",rpc="Detect",code="OK"}'
        values: '0+90x20'
      - series: 'farsight_requests_total{job="farsight",instance="car1:8080",rpc="Detect",code="INTERNAL"}'
        values: '0+10x20'
      - series: 'farsight_requests_total{job="farsight",instance="car2:8080",rpc="Detect",code="OK"}'
        values: '0+999x20'
      - series: 'farsight_requests_total{job="farsight",instance="car2:8080",rpc="Detect",code="INVALID_ARGUMENT"}'
        values: '0+1x20'
    alert_rule_test:
      - eval_time: 10m
        alertname: FarsightErrorRateHigh
        exp_alerts:
          - exp_labels: {severity: critical, job: farsight, instance: car1:8080}
            exp_annotations:
              summary: "10% of farsight requests failing on car1:8080"
              description: "farsight_requests_total with a code other than OK/2xx is over 5 % of all requests."

  # Learner database write failures and a sidecar that stops answering.
  - interval: 1m
    input_series:
      - series: 'farsight_learner_write_errors_total{job="farsight",instance="car1:8080"}'
        values: '0 0 0 1 1 1'
      - series: 'up{job="farsight",instance="car1:8080"}'
        values: '1 1 0 0 0 0'
    alert_rule_test:
      - eval_time: 4m
        alertname: FarsightLearnerWriteErrors
        exp_alerts:
          - exp_labels: {severity: warning, job: farsight, instance: car1:8080}
            exp_annotations:
              summary: "farsight cannot write its learner database on car1:8080"
              description: "farsight_learner_write_errors_total grew in the last 10 minutes (disk full or read-only state directory?)."
      - eval_time: 2m
        alertname: FarsightDown
        exp_alerts: []
      - eval_time: 4m
        alertname: FarsightDown
        exp_alerts:
          - exp_labels: {severity: critical, job: farsight, instance: car1:8080}
            exp_annotations:
              summary: "farsight on car1:8080 is not answering /metrics"
              description: "Prometheus could not scrape the sidecar for a minute."
