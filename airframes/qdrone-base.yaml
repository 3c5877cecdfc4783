# Quanser QDrone quadrotor: the base airframe of the training and inference domain (TID).
# Altitude loop: paper Table 4 (identified with DNN-MRFT). Tilt and yaw loops: the paper gives
# none, so these are assumed (plausible for a 1 kg ducted quadrotor) and marked so.
name: qdrone-base
description: Quanser QDrone, 1.0 kg ducted quadrotor, Intel Aero, motion capture at 120 Hz
autopilot: px4
mass_kg: 1.0
loops:
  altitude: {K_c: 75.0, K_d: 13.0, K_eq: 0.1415, T_p: 0.0224, T_1: 0.2776, tau: 0.0656, assumed: false}
  tilt: {K_c: 4.0, K_d: 0.4, K_eq: 40.0, T_p: 0.0224, T_1: 0.25, tau: 0.015,
         inertia_kg_m2: 0.0100, assumed: true}
  yaw: {K_c: 2.0, K_d: 0.2, K_eq: 20.0, T_p: 0.0224, T_1: 0.1, tau: 0.015,
        inertia_kg_m2: 0.0148, assumed: true}
streams:
  attitude_hz: 250
  local_position_ned_hz: 120
  highres_imu_hz: 250
  servo_output_raw_hz: 50
  position_target_local_ned_hz: 50
hold: {method: loiter, time_s: 3.0}
release: {method: gripper, gripper_instance: 1}
safety:
  min_height_m: 0.5
  max_speed_m_s: 0.3
  max_tilt_deg: 15
  hover_settle_s: 2.0
  allowed_modes: [POSCTL, OFFBOARD, AUTO.LOITER, AUTO.MISSION]
motors:
  # QDrone: motors 1 and 4 spin one way, 2 and 3 the other ((m1 + m4) − (m2 + m3) follows yaw).
  spin: [ccw, cw, cw, ccw]
  pwm_min: 1000
  pwm_max: 2000
