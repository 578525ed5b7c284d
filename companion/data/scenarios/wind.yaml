# Paper set-up with a steady 3 m/s wind from the west plus 1 m/s gusts, and 1 cm position noise on PX4's
# published estimate.
runs:
  - name: wind-1
    sleeve: {position_ned_m: [-14.5, 14.5, -11.1], yaw_deg: 90, length_m: 0.6, diameter_m: 0.06}
    start: {position_ned_m: [-12.5, 14.5, -15.5], yaw_deg: 30}
    wind: {mean_mps: [0.0, 3.0, 0.0], gust_mps: 1.0}
    position_noise_m: 0.01
    seed: 11
    timeout_s: 90
  - name: wind-2
    sleeve: {position_ned_m: [-14.5, 14.5, -11.1], yaw_deg: 90, length_m: 0.6, diameter_m: 0.06}
    start: {position_ned_m: [-14.5, 13.5, -15.5], yaw_deg: 30}
    wind: {mean_mps: [2.0, -2.0, 0.0], gust_mps: 1.5}
    position_noise_m: 0.01
    seed: 12
    timeout_s: 90
