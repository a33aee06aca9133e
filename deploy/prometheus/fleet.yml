# farsight fleet recording rules (docs/FLEET.md): the series the "fleet" Grafana dashboard
# (deploy/grafana/dashboards/farsight-fleet.json) reads, and what a vehicle's Prometheus sends
# to the long-term store (deploy/prometheus/remote-write.example.yml).
# Checked by `promtool check rules` and unit-tested by
# `promtool test rules deploy/prometheus/fleet.test.yml` (both run by tests/prometheus.rs).
#
# Labels: `vehicle` (server.vehicle of each sidecar, or the scrape target's label) and `camera`
# (the sidecar's camera ids, at most server.max_cameras per sidecar, the rest `other`); `job` and
# `instance` are aggregated away, so a sidecar's restart on another port does not split a
# vehicle's series. Names follow Prometheus' level:metric:operations convention.
groups:
  - name: farsight-fleet
    rules:
      # Share of frames with SR on over 5 minutes, per vehicle and camera: SR activations over
      # frames of every mode (baseline frames never use SR, so they count as SR off).
      - record: vehicle_camera:farsight_sr_activation:ratio_rate5m
        expr: |
          sum by (vehicle, camera) (rate(farsight_sr_activations_total[5m]))
            / sum by (vehicle, camera) (rate(farsight_frames_total[5m]))
      # The same per vehicle, all its cameras together.
      - record: vehicle:farsight_sr_activation:ratio_rate5m
        expr: |
          sum by (vehicle) (rate(farsight_sr_activations_total[5m]))
            / sum by (vehicle) (rate(farsight_frames_total[5m]))
      # Frames per second, per vehicle and camera.
      - record: vehicle_camera:farsight_frames:rate5m
        expr: sum by (vehicle, camera) (rate(farsight_frames_total[5m]))

      # Whole-pipeline time per frame, p50 and p95 over 5 minutes, per vehicle and over the
      # fleet (the histogram's buckets summed first, so the fleet quantile is of all frames).
      - record: vehicle:farsight_frame_duration_seconds:p50_5m
        expr: histogram_quantile(0.50, sum by (vehicle, le) (rate(farsight_frame_duration_seconds_bucket[5m])))
      - record: vehicle:farsight_frame_duration_seconds:p95_5m
        expr: histogram_quantile(0.95, sum by (vehicle, le) (rate(farsight_frame_duration_seconds_bucket[5m])))
      - record: fleet:farsight_frame_duration_seconds:p50_5m
        expr: histogram_quantile(0.50, sum by (le) (rate(farsight_frame_duration_seconds_bucket[5m])))
      - record: fleet:farsight_frame_duration_seconds:p95_5m
        expr: histogram_quantile(0.95, sum by (le) (rate(farsight_frame_duration_seconds_bucket[5m])))

      # The learned gate's far pass (docs/LEARNER.md): far detections it added (kept by fusion,
      # no near duplicates) per second of far-path time, and far-path seconds per adaptive frame
      # (skipped frames count 0: what the gate costs), per vehicle and camera.
      - record: vehicle_camera:farsight_far_yield_per_far_path_second:ratio_rate5m
        expr: |
          sum by (vehicle, camera) (rate(farsight_far_yield_total[5m]))
            / sum by (vehicle, camera) (rate(farsight_far_path_seconds_total[5m]))
      - record: vehicle_camera:farsight_far_path_seconds_per_frame:ratio_rate5m
        expr: |
          sum by (vehicle, camera) (rate(farsight_far_path_seconds_total[5m]))
            / sum by (vehicle, camera) (rate(farsight_frames_total{mode="adaptive"}[5m]))
      - record: vehicle:farsight_far_yield_per_far_path_second:ratio_rate5m
        expr: |
          sum by (vehicle) (rate(farsight_far_yield_total[5m]))
            / sum by (vehicle) (rate(farsight_far_path_seconds_total[5m]))

      # Cameras in each learner phase (farsight_learner_phase: 0 init, 1 learn, 2 optimize), per
      # vehicle, as a `phase` label. A camera counts once its sidecar has made an adaptive
      # decision for it since it started.
      - record: vehicle_phase:farsight_learner_cameras:count
        expr: |
          label_replace(count by (vehicle) (farsight_learner_phase == 0), "phase", "init", "", "")
            or label_replace(count by (vehicle) (farsight_learner_phase == 1), "phase", "learn", "", "")
            or label_replace(count by (vehicle) (farsight_learner_phase == 2), "phase", "optimize", "", "")
      - record: fleet_phase:farsight_learner_cameras:count
        expr: sum by (phase) (vehicle_phase:farsight_learner_cameras:count)
