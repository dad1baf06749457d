# The ViperX 300 6DOF (vx300s) arm and gripper built from Damiao DM-J MIT-mode CAN actuators:
# the arm behind `sim-can-arm` (the real CAN driver talking to the emulated actuators) and an
# example of the CAN arm config (docs/formats.md, "CAN arm config").
# Models follow the URDF's joint efforts (10/20/15/2/5/1 N m): DM-J8009 (54 N m) at the shoulder,
# DM-J4340 (28 N m) at waist and elbow, DM-J4310 (10 N m) at the wrist and the gripper.
# Mounting is mixed on purpose (a reversed shoulder, offset zeros), as on a real build.
format: rigvid.can_arm
version: 1
description: rigvid.drivers.descriptions.aloha:vx300s
bus: {interface: socketcan, channel: can0, bitrate: 1000000}
timing: {reply_timeout_s: 0.005, lost_after_s: 0.1, retries: 2}
max_step_rad: 0.2
max_temperature_c: 80
joints:
  - {joint: waist,        can_id: 0x01, master_id: 0x11, model: DM-J4340, direction: 1,  zero_offset_rad: 0.0,  kp: 80, kd: 2.0}
  - {joint: shoulder,     can_id: 0x02, master_id: 0x12, model: DM-J8009, direction: -1, zero_offset_rad: 0.3,  kp: 150, kd: 3.0}
  - {joint: elbow,        can_id: 0x03, master_id: 0x13, model: DM-J4340, direction: 1,  zero_offset_rad: -0.5, kp: 120, kd: 2.5}
  - {joint: forearm_roll, can_id: 0x04, master_id: 0x14, model: DM-J4310, direction: 1,  zero_offset_rad: 0.0,  kp: 30, kd: 0.8}
  - {joint: wrist_angle,  can_id: 0x05, master_id: 0x15, model: DM-J4310, direction: -1, zero_offset_rad: 0.0,  kp: 40, kd: 1.0}
  - {joint: wrist_rotate, can_id: 0x06, master_id: 0x16, model: DM-J4310, direction: 1,  zero_offset_rad: 1.0,  kp: 20, kd: 0.5}
gripper: {can_id: 0x07, master_id: 0x17, model: DM-J4310, direction: 1, zero_offset_rad: 0.0,
          closed_rad: -0.6213, open_rad: 1.4910, width_max_m: 0.072, kp: 15, kd: 0.5}
