# Safety configuration of the ALOHA ViperX 300 6DOF follower arm (base frame: metres, radians, seconds).
robot: aloha-vx300s
joints:
  margin_rad: 0.05
  velocity_scale: 0.5
  acceleration_scale: 0.8
  jerk_scale: 0.8
  max_step_rad: 0.05
tcp:
  manual_speed_m_s: 0.25
  auto_speed_m_s: 0.4
  auto_angular_speed_rad_s: 2.0
  auto_acceleration_m_s2: 1.0  # 1.5 outran the joints (4 rad/s^2): the downward gripper moves ~3.4 rad/m
  auto_angular_acceleration_rad_s2: 6.0
table:
  z_m: 0.0
  clearance_m: 0.005
workspace:
  - name: reach
    min: [-0.25, -0.65, -0.05]
    max: [0.75, 0.65, 0.75]
keep_out: []
monitored_links: [upper_forearm_link, wrist_link, ee_gripper_link]
