# EFRS service configuration. Every key is checked at start-up: an unknown key or an
# out-of-range value stops the service with a message naming it (exit code 2).

# Where frames and IMU samples come from: replay | simulated | rrf | live. With no hardware
# configured the service replays a bundled recording (relative paths: from the project root).
source:
  kind: replay
  path: fakes/recordings/indoor_level_stairs_up_level_ramp_down.mcap
  timing: realtime           # realtime | fast | stepped
  loop: true                 # serve it over and over (the filter and sync reset at each wrap)
# source:
#   kind: simulated          # render a walk on the fly
#   seed: 0
#   duration_s: 20.0
#   environment: indoor
# source:
#   kind: rrf                # a Royale recording, played by pmd's SDK (docs/royale-driver.md)
#   path: recordings/walk.rrf
#   imu: recordings/walk.mcap  # companion EFRS recording, aligned by Unix time; null: no IMU (stale_imu)
#   assume_level: false      # true (without imu): a fixed mount, a level IMU stands in
#   timing: realtime         # realtime | fast
#   loop: false
# source:
#   kind: live
#   imu_port: /dev/serial/by-id/usb-Xsens_...-if00-port0   # any pyserial URL
#   imu_baudrate: 115200
#   imu_rate_hz: 100
#   imu_outputs: [quaternion, acceleration, rate_of_turn]  # + rotation_matrix, euler_angles, free_acceleration,
#                          # magnetic_field, delta_v, delta_q, temperature, utc_time, status_byte, status_word
#   imu_precision: float32        # float32 | fp1220 | fp1632 | float64
#   imu_frame: ENU                # device's local frame (ENU | NED | NWU); samples are always ENU
#   imu_request_timeout_s: 0.5    # per Xbus request
#   imu_config_timeout_s: 3.0     # GoToConfig retried for this long at start-up
#   imu_stall_timeout_s: 1.0      # no frame this long -> restart the IMU
#   imu_stale_after_s: null       # no sample this long -> status stale; null: 3 sample periods (3 / imu_rate_hz)
#   imu_reconnect_backoff_s: [0.1, 2.0]   # first and longest delay between failed start-ups
#                                 # (a vanished port is polled every 50 ms, without growing the delay)
#   imu_history_s: 2.0            # samples kept for interpolation at camera timestamps
#   camera_id: null               # null: the first pico flexx found
#   camera_use_case: null         # null: the camera's 45 fps mode; with a roypy without numpy, the
#                                 # fastest mode its per-point copy keeps up with (see docs/royale-driver.md)
#   camera_exposure: auto         # auto | manual | exposure time in microseconds
#   camera_watchdog_s: 1.0        # no frame this long -> reopen the camera
#   camera_reconnect_backoff_s: [0.2, 1.0]  # first and longest delay between failed opens of a listed
#                                 # camera (an absent one is looked for every min(first, 0.1) s)

pipeline:
  frame_rate_hz: 25.0
  mount:
    # Camera x/y/z axes (columns) in the IMU frame. Default: optical axis = IMU +x,
    # camera right = IMU -y, camera down = IMU -z.
    camera_to_imu:
      - [0.0, 0.0, 1.0]
      - [-1.0, 0.0, 0.0]
      - [0.0, -1.0, 0.0]
    # A file written by `efrs calibrate` (standing still on level ground, a few seconds): its
    # corrected mount replaces camera_to_imu above, which must stay the mount it corrects.
    calibration: null
    # What is left of a pitch error (or what a knock adds later), learnt while walking: each frame
    # the filter is sure is level ground, in a long straight window, moves the correction by
    # `gain` of the slope it still sees (perception/mount_refine.py). Ramps and stairs never do.
    refine:
      enabled: true
      gain: 0.02
      max_deg: 3.5         # bound on the correction, and the steepest slope taken for level
      min_belief: 0.95
      min_window_m: 0.6
      max_residual_m: 0.01
  geometry:
    slab_half_width_m: 0.1   # eq. 2
    window_m: 1.0            # eq. 3
    pixel_m: 0.01            # eq. 3
    min_slab_points: 50
    max_range_m: 4.0
    flying_pixel_jump: 0.05  # mixed-depth pixels at edges: depth jump to both neighbours, fraction of depth
  stairs:
    # eq. 5's d. The paper prints 0.1 m, but a band of +-0.1 m spans two treads of a
    # 0.15 m riser; +-0.02 m holds one tread under ToF noise.
    inlier_distance_m: 0.02
    min_line_points: 10
    flight:
      # The flight's riser height and tread width (perception/flight.py): the median of its
      # frames' measurements in the last window_s, published beside each frame's own. Chosen on
      # validation walks 5000-5011 (window 0.5 / 1 / 2 / 3 / 5 s: height p90 2.1 / 1.2 / 1.2 /
      # 1.1 / 1.0 %); 3 s keeps a held value from outliving a flight's changes.
      enabled: true
      window_s: 3.0
      max_gap_s: 0.5           # frames further apart than this: another flight
      max_measurements: 128
  unknown:
    # "unknown" instead of a class where the view is none of them (perception/unknown.py);
    # the filter then holds its mode, published as held_mode. Tuned on scene seeds 31000+.
    enabled: true
    max_face_m: 0.26           # a vertical face taller than any riser: a wall, a door, legs
    min_floor_depth_m: 0.15    # nothing this far below the camera near the window's start: no floor
    min_window_m: 0.2          # horizontal window shorter than this: too little to judge
    max_fall_m: 0.08           # up stairs / level never fall this far below a step they rose
    min_step_run_m: 0.45       # one step, then this much flat without a second (treads are <= 0.40): a curb
    stairs_memory_s: 3.0       # ... unless a flight was in view this recently: then it is its last step
    min_belief: 0.25           # the filter's belief in its class below this: low confidence
    release_frames: 10         # clean frames before a seen obstacle's unknown is lifted
  countdown:
    # Distance and time to the next terrain change (perception/change_point.py finds the slab
    # profile's risers and slope breaks, perception/countdown.py tracks the next one in a
    # constant-velocity Kalman filter). Tuned on randomised seeds 30000-30015.
    enabled: true
    search_m: 2.0              # profile searched this far past the window's start
    min_break_deg: 3.0         # below the shallowest ramp (4 deg)
    accel_sd_mps2: 0.5         # the filter's process noise: a walker's speed changes this fast
    speed_drift_mps2: 0.1      # between two changes on one terrain the pace drifts this fast
    gate_sd: 4.0               # an edge this many sd from the track is another change
    confirm_hits: 3            # frames that must see a change before it is published
    coast_s: 1.5               # a change below the view (right before the foot) is followed this long
    lost_in_view_s: 0.4        # a change the view covers but does not show this long is dropped
    replace_after_s: 0.3       # a farther change replaces a tracked one unseen in view this long
    settled_speed_sd_mps: 0.08 # no time until the speed's sd is below this
    min_speed_mps: 0.2         # standing (slower than this): no time
    # The published sds add what the filter does not model, in proportion: chosen so that about
    # 68 % / 95 % of the errors fall within 1 / 2 sd on the tuning seeds (54 % / 84 % without).
    time_model_sd: 0.1         # of the time: the pace changes before the change is reached
    distance_model_sd: 0.02    # of the distance: levelling and range-scale errors
    resync_s: 1.5              # the filter's class, held this long with no change tracked, is underfoot
  filter:
    # raw | median_causal | hmm (online) | median_centred (offline only, `efrs evaluate`)
    kind: hmm
    environment: indoor      # picks the median window below
    median_window_indoor: 7
    median_window_outdoor: 11
    hmm_switch_probability: 0.012  # prior chance per frame that the class ahead changes
    hmm_min_likelihood: 0.002      # floor on each class probability: caps one frame's evidence
    # A real CNN errs in bursts: the hidden state is also whether it is in one, which starts with
    # hmm_burst_start per frame, goes on with hmm_burst_continue, and in which every class has
    # likelihood hmm_burst_likelihood (0: no bursts). These five chosen on the realistic
    # classifier's tuning seeds 0-9 over validation walks 5000-5023, kept only where the CNN's own
    # sequences of those walks and randomised walks 11000-11031 got no worse.
    hmm_burst_start: 0.0005
    hmm_burst_continue: 0.5
    hmm_burst_likelihood: 0.8
    # The gait swings a knee camera down to the feet, where a frame says nothing about the terrain
    # coming. pitch: the camera's pitch below the horizon by the IMU; from full to blind pitch a
    # frame's evidence counts 1 -> 0. reach: the same by how far ahead the window ends (a proxy
    # that also mutes the first riser of stairs underfoot). none: every frame counts. After a
    # reset the first 6 frames' evidence counts in full, so a start looking at the feet has a
    # belief to keep (filters.SETTLE_EVIDENCE_FRAMES).
    hmm_weighting: pitch
    hmm_full_pitch_deg: 40.0
    hmm_blind_pitch_deg: 55.0
    hmm_blind_reach_m: 0.8
    hmm_full_reach_m: 1.2
    # The countdown (below) tracks where the terrain changes before the CNN says what comes:
    # while it tracks a change to another class within hmm_change_within_m, that class's prior is
    # at least hmm_change_prior, so the CNN's first evidence of it switches (0: off). Chosen on
    # validation walks 5000-5011 and randomised walks 11000-11031.
    hmm_change_prior: 0.2
    hmm_change_within_m: 1.6
    # Once switched to the class of a change tracked <= hmm_hold_within_m ahead and <= hmm_hold_within_s
    # away at the walking speed, the next hmm_hold_frames frames leave the belief as it is: the knee's
    # swing down shows only the old terrain for a moment, which would switch back (0: never held).
    # Chosen on validation walks 5000-5023, randomised walks 11000-11031 and the realistic model's
    # tuning seeds 0-9 (a flat optimum over 0.8-1.2 m, 1.5-2.0 s, 16-32 frames).
    hmm_hold_within_m: 1.0
    hmm_hold_within_s: 2.0
    hmm_hold_frames: 24
  sync:
    method: slerp            # slerp: orientation at the frame's time (default) | latest: the paper's
    imu_max_age_ms: 50.0
    clock_window_s: 10.0
    # Fixed parts of each link's latency, invisible in the timestamps: calibrate them for
    # real hardware. These are the simulator's (camera 5-15 ms, IMU 1-3 ms after the event).
    camera_latency_ms: 5.0
    imu_latency_ms: 1.0
  classifier:
    # fp32: the network as trained (models/efrs_cnn.onnx); int8: its static int8 quantization
    # (models/efrs_cnn_int8.onnx, made by `efrs quantize`); figures for both in models/README.md.
    precision: int8
    # sparse: the network computed where the binary image has something (perception/sparse_cnn.py):
    # ~0.1 ms against onnxruntime's 0.42 (int8) / 0.64 (fp32) here. With int8 it computes the model as
    # onnxruntime does on x86-64 with AVX2, the arithmetic of the evaluation's figures, on every CPU
    # (the shipped model's 7-bit weights give onnxruntime the same integers on every x86-64 CPU; an
    # 8-bit model's differ where AVX2's pair sums saturate); onnxruntime: the model as a whole graph.
    engine: sparse
    # model: models/my_cnn.onnx    # instead of the shipped model of `precision`; metadata beside it (.json)
    intra_op_threads: 1

service:
  host: 127.0.0.1            # loopback only; another address is an explicit choice, said at start-up
  port: 8000
  max_rate_hz: 40.0          # the loop processes at most this many frames a second
  max_age_ms: 100.0          # an estimate older than this is served as invalid, reason 'stale'
  view_max_hz: 10.0          # the status page's side view
  long_poll_max_ms: 10000
  ws_ping_s: 5.0
  recordings_dir: recordings # relative to the working directory
  max_recording_s: 3600.0
  # Foxglove-viewable channels beside the lossless ones (docs/recording-format.md): the depth as an
  # image, a decimated cloud, the levelled slab, the CNN's image, the frame transforms.
  viewable:
    enabled: true            # recordings carry them (efrs record, the API's); efrs export-foxglove adds them later
    cloud_rate_hz: 5.0       # all of them at most this often (5 Hz: <= 30 kB extra per frame at 15 fps)
    cloud_stride: 4          # the cloud: every 4th pixel of every 4th row; the slab: every 4th point
    live_port: null          # efrs serve's Foxglove WebSocket server on 127.0.0.1 (--foxglove sets 8765)
  api_token: null            # set one (or EFRS_API_TOKEN) to enable recording control; null: disabled
  cors_origins: []           # closed
