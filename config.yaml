# EFRS service configuration. Every key is checked at start-up: an unknown key or an
# out-of-range value stops the service with a message naming it (exit code 2).

# Where frames and IMU samples come from: simulated | replay | live
source:
  kind: simulated
  seed: 0
  duration_s: 20.0
  environment: indoor

pipeline:
  frame_rate_hz: 25.0
  mount:
    # Camera x/y/z axes (columns) in the IMU frame. Default: optical axis = IMU +x,
    # camera right = IMU -y, camera down = IMU -z.
    camera_to_imu:
      - [0.0, 0.0, 1.0]
      - [-1.0, 0.0, 0.0]
      - [0.0, -1.0, 0.0]
  geometry:
    slab_half_width_m: 0.1   # eq. 2
    window_m: 1.0            # eq. 3
    pixel_m: 0.01            # eq. 3
    min_slab_points: 50
    max_range_m: 4.0
  stairs:
    # eq. 5's d. The paper prints 0.1 m, but a band of +-0.1 m spans two treads of a
    # 0.15 m riser; +-0.02 m holds one tread under ToF noise.
    inlier_distance_m: 0.02
    min_line_points: 10
  filter:
    kind: median_causal      # raw | median_causal | median_centred
    environment: indoor      # picks the window below
    median_window_indoor: 7
    median_window_outdoor: 11
  sync:
    imu_max_age_ms: 50.0
  classifier:
    kind: geometric_stand_in
