# Harder geometry: another sleeve yaw seen from a lower, offset start over a village; a forward-tilted camera
# over forest; a bundle of parallel conductors beside the sleeve's.
runs:
  - name: yaw35-low
    sleeve: {position_ned_m: [3.0, -2.0, -9.0], yaw_deg: 35, length_m: 0.5, diameter_m: 0.05}
    conductor: {diameter_m: 0.028}
    start: {position_ned_m: [3.6, -1.4, -11.5], yaw_deg: -120}
    ground: village
    seed: 21
    timeout_s: 90
  - name: tilted-camera
    sleeve: {position_ned_m: [-14.5, 14.5, -11.1], yaw_deg: 90, length_m: 0.6, diameter_m: 0.06}
    start: {position_ned_m: [-14.0, 15.0, -15.0], yaw_deg: 0}
    camera_tilt_deg: 10
    ground: forest
    seed: 22
    timeout_s: 90
  - name: bundle
    sleeve: {position_ned_m: [0.0, 0.0, -12.0], yaw_deg: -60, length_m: 0.7, diameter_m: 0.065}
    conductor: {diameter_m: 0.03, extra_offsets_m: [0.45, -0.45, 6.0]}
    start: {position_ned_m: [1.5, 1.0, -16.0], yaw_deg: 45}
    seed: 23
    timeout_s: 90
