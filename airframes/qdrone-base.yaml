# Quanser QDrone quadrotor: the base airframe of the training and inference domain (TID).
# Altitude loop: paper Table 4 (identified with DNN-MRFT). Tilt loop: the paper gives none, so it
# is assumed (plausible for a 1 kg ducted quadrotor) and marked so. Yaw loop: partly identified,
# see below.
name: qdrone-base
description: Quanser QDrone, 1.0 kg ducted quadrotor, Intel Aero, motion capture at 120 Hz
autopilot: px4
mass_kg: 1.0
loops:
  altitude: {K_c: 75.0, K_d: 13.0, K_eq: 0.1415, T_p: 0.0224, T_1: 0.2776, tau: 0.0656, assumed: false}
  tilt: {K_c: 4.0, K_d: 0.4, K_eq: 40.0, T_p: 0.0224, T_1: 0.25, tau: 0.015,
         inertia_kg_m2: 0.0100, assumed: true}
  # Yaw, from the four real flights in shared/data/qdrone-real (syt-flight1..4, 1 kHz;
  # `python -m companion.sim.calibration`, docs/simulator.md "The base's yaw loop"):
  # K_c, K_d: least squares of the motors' yaw output (m1 + m4 − m2 − m3) on yaw and yaw rate
  #   (5 Hz zero-phase low-pass), whole flights, one fixed reference per flight: 1.316, 0.979,
  #   R² 0.976 (0.94–0.98 per flight).
  # T_1: not identifiable on its own; chosen so that the closed loop's slowest pole is the yaw's
  #   measured return rate after a twist, 1.40/s (8 twists, 1.01–1.76), given K_eq.
  # Assumed: K_eq (the flights carry no known torque, and in closed loop the free response does
  #   not separate K_eq from T_1), T_p (the altitude loop's propulsion), tau, the inertia
  #   (Quanser's published Jzz order of magnitude).
  yaw: {K_c: 1.32, K_d: 0.98, K_eq: 20.0, T_p: 0.0224, T_1: 1.7, tau: 0.015,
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
