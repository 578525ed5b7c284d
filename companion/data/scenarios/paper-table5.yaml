# The paper's table 5 set-up (Gazebo ENU converted to PX4 local NED): sleeve at ENU (14.5, -14.5, 11.1)
# with its axis along ENU x = NED yaw 90 deg; ground at z = 0; four starts 4.4 m above it, initial yaw 30 deg.
runs:
  - name: table5-1
    sleeve: {position_ned_m: [-14.5, 14.5, -11.1], yaw_deg: 90, length_m: 0.6, diameter_m: 0.06}
    conductor: {diameter_m: 0.03}
    start: {position_ned_m: [-12.5, 14.5, -15.5], yaw_deg: 30}
    seed: 1
    timeout_s: 90
  - name: table5-2
    sleeve: {position_ned_m: [-14.5, 14.5, -11.1], yaw_deg: 90, length_m: 0.6, diameter_m: 0.06}
    conductor: {diameter_m: 0.03}
    start: {position_ned_m: [-14.5, 15.5, -15.5], yaw_deg: 30}
    seed: 2
    timeout_s: 90
  - name: table5-3
    sleeve: {position_ned_m: [-14.5, 14.5, -11.1], yaw_deg: 90, length_m: 0.6, diameter_m: 0.06}
    conductor: {diameter_m: 0.03}
    start: {position_ned_m: [-16.5, 14.5, -15.5], yaw_deg: 30}
    seed: 3
    timeout_s: 90
  - name: table5-4
    sleeve: {position_ned_m: [-14.5, 14.5, -11.1], yaw_deg: 90, length_m: 0.6, diameter_m: 0.06}
    conductor: {diameter_m: 0.03}
    start: {position_ned_m: [-14.5, 13.5, -15.5], yaw_deg: 30}
    seed: 4
    timeout_s: 90
