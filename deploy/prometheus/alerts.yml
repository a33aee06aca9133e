# farsight alerting rules. Checked by `promtool check rules` and unit-tested by
# `promtool test rules deploy/prometheus/alerts.test.yml` (both run by tests/prometheus.rs).
groups:
  - name: farsight-recording
    rules:
      # p95 / p50 of the whole-pipeline time per frame over 5 minutes, per scraped sidecar.
      - record: farsight:frame_duration_seconds:p95_5m
        expr: histogram_quantile(0.95, sum by (job, instance, le) (rate(farsight_frame_duration_seconds_bucket[5m])))
      - record: farsight:frame_duration_seconds:p50_5m
        expr: histogram_quantile(0.50, sum by (job, instance, le) (rate(farsight_frame_duration_seconds_bucket[5m])))
      # Share of finished requests that did not succeed (gRPC code other than OK, HTTP status
      # other than 2xx). DetectStream counts once per stream, when the stream ends.
      - record: farsight:request_errors:ratio_5m
        expr: |
          sum by (job, instance) (rate(farsight_requests_total{code!~"OK|2.."}[5m]))
            / sum by (job, instance) (rate(farsight_requests_total[5m]))

  - name: farsight-alerts
    rules:
      # The learned gate skips the far pass where it expects too little yield for its cost, and
      # explores a share of those frames: their yield estimates what the skipped ones lost
      # (farsight_learner_capture_ratio, docs/LEARNER.md). optimize holds it at
      # learner.capture_target (0.9 by default); well below that for long means the gate skips
      # frames where the far pass finds things. Only cameras that sent frames in the last 5 minutes.
      - alert: FarsightFarYieldCaptureLow
        expr: |
          farsight_learner_capture_ratio < 0.8
            and on (job, instance, camera)
              sum by (job, instance, camera) (rate(farsight_frames_total[5m])) > 0
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: "The gate captures {{ $value | humanizePercentage }} of the far-pass yield on camera {{ $labels.camera }} ({{ $labels.instance }})"
          description: "farsight_learner_capture_ratio has stayed below 80 % for 15 minutes: the far pass finds detections on frames the gate skips."

      # Frame budget: 1 s per frame, the stock CPU models' dynamic mode on a 2-core machine being
      # ~0.7 s. A vehicle's budget is its camera period (0.1 s at 10 Hz): edit the number here.
      - alert: FarsightFrameLatencyOverBudget
        expr: farsight:frame_duration_seconds:p95_5m > 1.0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "p95 frame time {{ $value | humanizeDuration }} on {{ $labels.instance }} (budget 1 s)"
          description: "The 5-minute p95 of farsight_frame_duration_seconds is over the frame budget."

      # More than 5 % of requests failing for 5 minutes (at least one failure per minute, so a
      # single failed request on an idle sidecar does not page).
      - alert: FarsightErrorRateHigh
        expr: |
          farsight:request_errors:ratio_5m > 0.05
            and on (job, instance)
              sum by (job, instance) (rate(farsight_requests_total{code!~"OK|2.."}[5m])) * 60 >= 1
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "{{ $value | humanizePercentage }} of farsight requests failing on {{ $labels.instance }}"
          description: "farsight_requests_total with a code other than OK/2xx is over 5 % of all requests."

      - alert: FarsightLearnerWriteErrors
        expr: increase(farsight_learner_write_errors_total[10m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "farsight cannot write its learner database on {{ $labels.instance }}"
          description: "farsight_learner_write_errors_total grew in the last 10 minutes (disk full or read-only state directory?)."

      - alert: FarsightDown
        expr: up{job="farsight"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "farsight on {{ $labels.instance }} is not answering /metrics"
          description: "Prometheus could not scrape the sidecar for a minute."
