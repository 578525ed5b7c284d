# /etc/companion/config.yaml on the drone. Every key is optional; `companion config show` prints them all.
camera:
  source: realsense          # live D455
  width_px: 848
  height_px: 480
  fps: 30
  # camera looks straight down, top of the image toward the nose; measure the offset on your airframe
  R_body_cam: [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
  t_body_cam_m: [0.10, 0.0, 0.08]
detector:
  threads: 1                 # onnxruntime intra-op threads (1 leaves a core to the camera and the loop)
  spin_wait: false           # with threads > 1: pool threads sleep between operators instead of spinning
  score_threshold: 0.35
guidance:
  rate_hz: 50
  dock_height_m: 1.0
  delta_m: 0.5
  min_clearance_m: 0.9
  max_radius_m: 10.0
mavlink:
  url: "udpin:127.0.0.1:14540"      # mavlink-router delivers PX4 and the GCS here
  system_id: 1
  component_id: 191
  gcs_system_ids: [255]
  signing_key_file: /etc/companion/mavlink.key   # 32 bytes, mode 0600, owner companion
record:
  frame_decimation: 3
log_level: info
