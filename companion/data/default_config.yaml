# companion default configuration (mirrors the built-in defaults; a test keeps them equal).
# Deployed at /etc/companion/config.yaml; every key is optional.
camera:
  source: realsense
  path: null
  serial: null
  scenario: paper-table5
  width_px: 848
  height_px: 480
  fps: 30
  intrinsics: null
  R_body_cam:
  - [0.0, -1.0, 0.0]
  - [1.0, 0.0, 0.0]
  - [0.0, 0.0, 1.0]
  t_body_cam_m: [0.0, 0.0, 0.0]
  frame_timeout_s: 1.0
  color_topic: /camera/camera/color/image_raw
  depth_topic: /camera/camera/aligned_depth_to_color/image_raw
  info_topic: /camera/camera/color/camera_info
  max_depth_m: 10.0
detector: {model: null, score_threshold: 0.35, nms_iou: 0.5, num_classes: 1, class_id: 0,
  threads: 1, spin_wait: false, max_detections: 20}
localization:
  roi_margin_px: 6.0
  roi_margin_frac: 0.15
  kmeans_k: 3
  kmeans_iters: 12
  min_cluster_px: 20
  min_depth_samples: 5
  max_depth_m: 10.0
  min_depth_m: 0.3
  tracker_gate_sigma: 4.0
  tracker_min_observations: 8
  tracker_confident_sigma_m: 0.05
  tracker_confident_sigma_yaw_deg: 3.0
  tracker_meas_sigma_m: 0.03
  tracker_meas_sigma_yaw_deg: 2.0
  tracker_reset_after_rejects: 15
  tracker_drift_m_per_sqrt_s: 0.01
  expected_length_m: [0.2, 2.0]
  expected_diameter_m: [0.01, 0.2]
  stereo_baseline_m: 0.095
  depth_to_color_x_m: 0.059
  depth_min_fov_deg: [84.0, 57.0]
guidance:
  rate_hz: 50.0
  dock_height_m: 1.0
  delta_m: 0.5
  dock_point_body_m: [0.0, 0.0, 0.0]
  max_speed_h_mps: 1.0
  max_speed_v_mps: 0.5
  max_yaw_rate_dps: 30.0
  final_descent_speed_mps: 0.2
  offboard_warmup_s: 1.0
  arm_max_speed_mps: 0.5
  arm_max_drift_m: 1.0
  offboard_accept_timeout_s: 3.0
  brake_mps2: 0.5
  brake_yaw_dps2: 90.0
  identify_timeout_s: 20.0
  adjust_timeout_s: 120.0
  max_target_jump_m: 0.3
  max_target_jump_deg: 10.0
  max_target_drift_mps: 0.05
  max_target_drift_dps: 0.5
  max_target_drift_h_m: 0.5
  max_target_drift_v_m: 0.1
  max_target_drift_yaw_deg: 5.0
  position_tolerance_m: 0.05
  yaw_tolerance_deg: 2.0
  hold_time_s: 2.0
  target_lost_hold_s: 1.0
  target_lost_abort_s: 5.0
  frame_stale_s: 0.5
  link_timeout_s: 1.5
  heartbeat_timeout_s: 2.5
  min_clearance_m: 0.9
  max_radius_m: 10.0
  max_step_m: 0.25
  abort_climb_m: 3.0
  abort_hold_s: 3.0
  hand_back_timeout_s: 3.0
mavlink:
  url: udpin:127.0.0.1:14540
  gcs_url: null
  system_id: 1
  component_id: 191
  autopilot_system_id: 1
  autopilot_component_id: 1
  gcs_system_ids: [255]
  signing_key_file: null
  heartbeat_timeout_s: 2.5
  baud: 921600
record: {frame_decimation: 1, compress_color: false}
log_level: info
