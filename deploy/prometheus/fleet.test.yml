# Unit tests of fleet.yml: `promtool test rules deploy/prometheus/fleet.test.yml` (run by
# tests/prometheus.rs). Series values use promtool's expanding notation: 'a+bxN' = a, a+b, ...
# (N+1 samples, one per `interval`).
#
# Two vehicles as two sidecars each would expose them (every series labelled vehicle=…, from
# server.vehicle): car1 with cameras front and rear, car2 with front (frames of two modes) and a
# camera side still in init. car1's sidecar moved port at 10m (instance changed): its series go
# on under the same vehicle and camera.
rule_files:
  - fleet.yml
evaluation_interval: 1m

tests:
  - interval: 1m
    input_series:
      # car1/front: 60 frames a minute, 30 with SR (50 %); scraped from two instances in turn.
      - series: 'farsight_frames_total{job="farsight",instance="car1:8080",vehicle="car1",camera="front",mode="adaptive"}'
        values: '0+60x10 _x10'
      - series: 'farsight_frames_total{job="farsight",instance="car1:8081",vehicle="car1",camera="front",mode="adaptive"}'
        values: '_x10 0+60x10'
      - series: 'farsight_sr_activations_total{job="farsight",instance="car1:8080",vehicle="car1",camera="front"}'
        values: '0+30x10 _x10'
      - series: 'farsight_sr_activations_total{job="farsight",instance="car1:8081",vehicle="car1",camera="front"}'
        values: '_x10 0+30x10'
      # car1/rear: 60 frames a minute, 15 with SR (25 %).
      - series: 'farsight_frames_total{job="farsight",instance="car1:8080",vehicle="car1",camera="rear",mode="adaptive"}'
        values: '0+60x20'
      - series: 'farsight_sr_activations_total{job="farsight",instance="car1:8080",vehicle="car1",camera="rear"}'
        values: '0+15x20'
      # car2/front: 60 adaptive + 60 baseline frames a minute, 30 with SR (25 % of all).
      - series: 'farsight_frames_total{job="farsight",instance="car2:8080",vehicle="car2",camera="front",mode="adaptive"}'
        values: '0+60x20'
      - series: 'farsight_frames_total{job="farsight",instance="car2:8080",vehicle="car2",camera="front",mode="baseline"}'
        values: '0+60x20'
      - series: 'farsight_sr_activations_total{job="farsight",instance="car2:8080",vehicle="car2",camera="front"}'
        values: '0+30x20'

      # Frame time, 8 frames a minute per vehicle. car1: 4 in (0, 0.1] s, 4 in (0.1, 0.5] s;
      # car2: all 8 in (0.5, 1] s.
      - series: 'farsight_frame_duration_seconds_bucket{job="farsight",instance="car1:8080",vehicle="car1",le="0.1"}'
        values: '0+4x20'
      - series: 'farsight_frame_duration_seconds_bucket{job="farsight",instance="car1:8080",vehicle="car1",le="0.5"}'
        values: '0+8x20'
      - series: 'farsight_frame_duration_seconds_bucket{job="farsight",instance="car1:8080",vehicle="car1",le="1"}'
        values: '0+8x20'
      - series: 'farsight_frame_duration_seconds_bucket{job="farsight",instance="car1:8080",vehicle="car1",le="+Inf"}'
        values: '0+8x20'
      - series: 'farsight_frame_duration_seconds_bucket{job="farsight",instance="car2:8080",vehicle="car2",le="0.1"}'
        values: '0x20'
      - series: 'farsight_frame_duration_seconds_bucket{job="farsight",instance="car2:8080",vehicle="car2",le="0.5"}'
        values: '0x20'
      - series: 'farsight_frame_duration_seconds_bucket{job="farsight",instance="car2:8080",vehicle="car2",le="1"}'
        values: '0+8x20'
      - series: 'farsight_frame_duration_seconds_bucket{job="farsight",instance="car2:8080",vehicle="car2",le="+Inf"}'
        values: '0+8x20'

      # The gate's far passes. car1/rear: 12 far detections and 3 s of far path a minute; car2/front:
      # 6 detections and 6 s a minute (its baseline frames have no far pass and do not count).
      - series: 'farsight_far_yield_total{job="farsight",instance="car1:8080",vehicle="car1",camera="rear"}'
        values: '0+12x20'
      - series: 'farsight_far_path_seconds_total{job="farsight",instance="car1:8080",vehicle="car1",camera="rear"}'
        values: '0+3x20'
      - series: 'farsight_far_yield_total{job="farsight",instance="car2:8080",vehicle="car2",camera="front"}'
        values: '0+6x20'
      - series: 'farsight_far_path_seconds_total{job="farsight",instance="car2:8080",vehicle="car2",camera="front"}'
        values: '0+6x20'

      # Learner phases (0 init, 1 learn, 2 optimize).
      - series: 'farsight_learner_phase{job="farsight",instance="car1:8080",vehicle="car1",camera="front"}'
        values: '2x20'
      - series: 'farsight_learner_phase{job="farsight",instance="car1:8080",vehicle="car1",camera="rear"}'
        values: '1x20'
      - series: 'farsight_learner_phase{job="farsight",instance="car2:8080",vehicle="car2",camera="front"}'
        values: '2x20'
      - series: 'farsight_learner_phase{job="farsight",instance="car2:8080",vehicle="car2",camera="side"}'
        values: '0x20'

    promql_expr_test:
      - expr: vehicle_camera:farsight_sr_activation:ratio_rate5m
        eval_time: 8m
        exp_samples:
          - labels: 'vehicle_camera:farsight_sr_activation:ratio_rate5m{vehicle="car1",camera="front"}'
            value: 0.5
          - labels: 'vehicle_camera:farsight_sr_activation:ratio_rate5m{vehicle="car1",camera="rear"}'
            value: 0.25
          - labels: 'vehicle_camera:farsight_sr_activation:ratio_rate5m{vehicle="car2",camera="front"}'
            value: 0.25
      # After the move to port 8081 (and once the old instance's 5 minutes are past): one series
      # per vehicle and camera still, at the same ratio.
      - expr: vehicle_camera:farsight_sr_activation:ratio_rate5m{vehicle="car1"}
        eval_time: 18m
        exp_samples:
          - labels: 'vehicle_camera:farsight_sr_activation:ratio_rate5m{vehicle="car1",camera="front"}'
            value: 0.5
          - labels: 'vehicle_camera:farsight_sr_activation:ratio_rate5m{vehicle="car1",camera="rear"}'
            value: 0.25
      - expr: vehicle:farsight_sr_activation:ratio_rate5m
        eval_time: 8m
        exp_samples:
          - labels: 'vehicle:farsight_sr_activation:ratio_rate5m{vehicle="car1"}'
            value: 0.375
          - labels: 'vehicle:farsight_sr_activation:ratio_rate5m{vehicle="car2"}'
            value: 0.25
      - expr: vehicle_camera:farsight_frames:rate5m
        eval_time: 8m
        exp_samples:
          - labels: 'vehicle_camera:farsight_frames:rate5m{vehicle="car1",camera="front"}'
            value: 1
          - labels: 'vehicle_camera:farsight_frames:rate5m{vehicle="car1",camera="rear"}'
            value: 1
          - labels: 'vehicle_camera:farsight_frames:rate5m{vehicle="car2",camera="front"}'
            value: 2

      # car1: p50 at the top of (0, 0.1]; p95 = 0.1 + 0.4·(7.6−4)/4 = 0.46. car2: p50 = 0.5 +
      # 0.5·4/8 = 0.75, p95 = 0.5 + 0.5·7.6/8 = 0.975. Fleet (16 a minute): p50 = 0.1 + 0.4·4/4
      # = 0.5, p95 = 0.5 + 0.5·(15.2−8)/8 = 0.95. Rounded to the millisecond against float noise.
      - expr: round(vehicle:farsight_frame_duration_seconds:p50_5m, 0.001)
        eval_time: 8m
        exp_samples:
          - labels: '{vehicle="car1"}'
            value: 0.1
          - labels: '{vehicle="car2"}'
            value: 0.75
      - expr: round(vehicle:farsight_frame_duration_seconds:p95_5m, 0.001)
        eval_time: 8m
        exp_samples:
          - labels: '{vehicle="car1"}'
            value: 0.46
          - labels: '{vehicle="car2"}'
            value: 0.975
      - expr: round(fleet:farsight_frame_duration_seconds:p50_5m, 0.001)
        eval_time: 8m
        exp_samples:
          - labels: '{}'
            value: 0.5
      - expr: round(fleet:farsight_frame_duration_seconds:p95_5m, 0.001)
        eval_time: 8m
        exp_samples:
          - labels: '{}'
            value: 0.95

      # Yield per far-path second: car1/rear 12/3 = 4, car2/front 6/6 = 1; far-path seconds per
      # adaptive frame: 3/60 = 0.05 and 6/60 = 0.1.
      - expr: vehicle_camera:farsight_far_yield_per_far_path_second:ratio_rate5m
        eval_time: 8m
        exp_samples:
          - labels: 'vehicle_camera:farsight_far_yield_per_far_path_second:ratio_rate5m{vehicle="car1",camera="rear"}'
            value: 4
          - labels: 'vehicle_camera:farsight_far_yield_per_far_path_second:ratio_rate5m{vehicle="car2",camera="front"}'
            value: 1
      - expr: vehicle:farsight_far_yield_per_far_path_second:ratio_rate5m
        eval_time: 8m
        exp_samples:
          - labels: 'vehicle:farsight_far_yield_per_far_path_second:ratio_rate5m{vehicle="car1"}'
            value: 4
          - labels: 'vehicle:farsight_far_yield_per_far_path_second:ratio_rate5m{vehicle="car2"}'
            value: 1
      - expr: round(vehicle_camera:farsight_far_path_seconds_per_frame:ratio_rate5m, 0.0001)
        eval_time: 8m
        exp_samples:
          - labels: '{vehicle="car1",camera="rear"}'
            value: 0.05
          - labels: '{vehicle="car2",camera="front"}'
            value: 0.1

      - expr: vehicle_phase:farsight_learner_cameras:count
        eval_time: 5m
        exp_samples:
          - labels: 'vehicle_phase:farsight_learner_cameras:count{vehicle="car1",phase="learn"}'
            value: 1
          - labels: 'vehicle_phase:farsight_learner_cameras:count{vehicle="car1",phase="optimize"}'
            value: 1
          - labels: 'vehicle_phase:farsight_learner_cameras:count{vehicle="car2",phase="init"}'
            value: 1
          - labels: 'vehicle_phase:farsight_learner_cameras:count{vehicle="car2",phase="optimize"}'
            value: 1
      - expr: fleet_phase:farsight_learner_cameras:count
        eval_time: 5m
        exp_samples:
          - labels: 'fleet_phase:farsight_learner_cameras:count{phase="init"}'
            value: 1
          - labels: 'fleet_phase:farsight_learner_cameras:count{phase="learn"}'
            value: 1
          - labels: 'fleet_phase:farsight_learner_cameras:count{phase="optimize"}'
            value: 2
