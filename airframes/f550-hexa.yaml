# DJI F550 hexarotor: the paper's test airframe. Altitude loop: paper Table 4. Tilt and yaw
# loops: assumed (the paper gives none), with the same propulsion time constant T_p.
name: f550-hexa
description: DJI F550 hexarotor, 2.26 kg, NAVIO2 on a Raspberry Pi 3B+, Xsens MTi-610 IMU
autopilot: ardupilot
mass_kg: 2.26
loops:
  altitude: {K_c: 24.809, K_d: 7.4476, K_eq: 0.5090, T_p: 0.3, T_1: 0.2, tau: 0.0128, assumed: false}
  tilt: {K_c: 6.0, K_d: 1.5, K_eq: 25.0, T_p: 0.3, T_1: 0.1, tau: 0.0128,
         inertia_kg_m2: 0.030, assumed: true}
  yaw: {K_c: 1.5, K_d: 0.45, K_eq: 8.0, T_p: 0.3, T_1: 0.15, tau: 0.0128,
        inertia_kg_m2: 0.050, assumed: true}
streams:
  attitude_hz: 100
  local_position_ned_hz: 50
  highres_imu_hz: 200
  servo_output_raw_hz: 50
  position_target_local_ned_hz: 10
hold: {method: guided, time_s: 3.0}
release: {method: servo, servo: 9, pwm_closed: 1100, pwm_open: 1900}
safety:
  min_height_m: 1.0
  max_speed_m_s: 0.3
  max_tilt_deg: 15
  hover_settle_s: 2.0
  allowed_modes: [GUIDED, LOITER, POSHOLD, AUTO]
motors:
  # ArduPilot Hexa-X order: motors 1, 3, 6 clockwise, 2, 4, 5 counter-clockwise, as SERVO1..6;
  # check your frame's motor order.
  spin: [cw, ccw, cw, ccw, ccw, cw]
  pwm_min: 1000
  pwm_max: 2000
