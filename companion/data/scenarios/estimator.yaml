# The paper's table 5 set-up flown on an imperfect state estimate: the vehicle publishes and flies its
# estimate (PX4's EKF), which is off by a wandering position bias (first-order Gauss-Markov: one-sigma per
# axis, correlation time tau_s, seen through a 5 s lag: smoothing_s) and a constant heading error, drawn
# from the run's seed. "gnss": a plain GNSS fix (a bias that moves decimetres within an approach); "rtk": an
# RTK fix. Each run holds 30 s once docked (hold_s), as for the radiography job, and must stay in HOLD.
runs:
  - name: gnss-1
    sleeve: {position_ned_m: [-14.5, 14.5, -11.1], yaw_deg: 90, length_m: 0.6, diameter_m: 0.06}
    conductor: {diameter_m: 0.03}
    start: {position_ned_m: [-12.5, 14.5, -15.5], yaw_deg: 30}
    estimate_error: {horizontal_m: 0.3, vertical_m: 0.1, tau_s: 60, yaw_deg: 2.0}
    seed: 31
    hold_s: 30
    timeout_s: 90
  - name: gnss-2
    sleeve: {position_ned_m: [-14.5, 14.5, -11.1], yaw_deg: 90, length_m: 0.6, diameter_m: 0.06}
    conductor: {diameter_m: 0.03}
    start: {position_ned_m: [-14.5, 15.5, -15.5], yaw_deg: 30}
    estimate_error: {horizontal_m: 0.3, vertical_m: 0.1, tau_s: 60, yaw_deg: 2.0}
    seed: 32
    hold_s: 30
    timeout_s: 90
  - name: rtk-1
    sleeve: {position_ned_m: [-14.5, 14.5, -11.1], yaw_deg: 90, length_m: 0.6, diameter_m: 0.06}
    conductor: {diameter_m: 0.03}
    start: {position_ned_m: [-16.5, 14.5, -15.5], yaw_deg: 30}
    estimate_error: {horizontal_m: 0.02, vertical_m: 0.03, tau_s: 60, yaw_deg: 0.5}
    seed: 33
    hold_s: 30
    timeout_s: 90
  - name: rtk-2
    sleeve: {position_ned_m: [-14.5, 14.5, -11.1], yaw_deg: 90, length_m: 0.6, diameter_m: 0.06}
    conductor: {diameter_m: 0.03}
    start: {position_ned_m: [-14.5, 13.5, -15.5], yaw_deg: 30}
    estimate_error: {horizontal_m: 0.02, vertical_m: 0.03, tau_s: 60, yaw_deg: 0.5}
    seed: 34
    hold_s: 30
    timeout_s: 90
