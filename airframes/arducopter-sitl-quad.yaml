# Made by `companion identify` from a flight log: the loops' plants fitted from the motors to the
# motion, their controllers read from the autopilot's parameters (each loop's 'identified'
# record says what came from where and how well it predicts a held-out part of the flight).
# Review the service's sections (streams, hold, release, safety) for your vehicle.
name: arducopter-sitl-quad
description: identified by companion identify from arducopter-sitl-quad.tlog (ardupilot, 4 motors)
autopilot: ardupilot
mass_kg: 3.0
loops:
  altitude:
    K_eq: 25.1453
    T_p: 0.0079406
    T_1: 3.71233
    tau: 0.00610249
    assumed: false
    controller:
      kind: cascade
      outer_p: 1.0
      rate: {P: 5.0, error_hz: 5.0, d_hz: 5.0}
      accel: {P: 0.5, I: 1.0, error_hz: 20.0}
      accel_feedback_hz: 20.0
      rate_feedback_hz: 0.0
      scale: 0.1
      output_hz: 2.0
    identified:
      notes: [K_eq = g / hover throttle 0.39 (MOT_THST_HOVER), the motors' hover PWM through ArduPilot's
          thrust curve gives 0.390, 'T_p, tau, T_1 fitted from the motors'' mean PWM to the vertical acceleration',
        controller read from 15 parameters, output filter 2 Hz from ArduCopter's code]
      fit_r2: 0.99974
      holdout_r2: 0.999748
      fit_s: 19.0025
      holdout_s: 15.9975
      windows: excitation repetitions 1 and 2
      parameters: {INS_ACCEL_FILTER: 20.0, MOT_THST_HOVER: 0.39, PSC_ACCZ_D: 0.0, PSC_ACCZ_FF: 0.0, PSC_ACCZ_FLTD: 0.0,
        PSC_ACCZ_FLTE: 20.0, PSC_ACCZ_FLTT: 0.0, PSC_ACCZ_I: 1.0, PSC_ACCZ_P: 0.5, PSC_POSZ_P: 1.0, PSC_VELZ_D: 0.0,
        PSC_VELZ_FF: 0.0, PSC_VELZ_FLTD: 5.0, PSC_VELZ_FLTE: 5.0, PSC_VELZ_I: 0.0, PSC_VELZ_P: 5.0}
  tilt:
    K_eq: 40.0
    T_p: 0.0079406
    T_1: 0.25
    tau: 0.00610249
    inertia_kg_m2: 0.0624025
    assumed: true
    controller:
      kind: cascade
      outer_p: 4.5
      rate: {P: 0.135, I: 0.135, D: 0.0036, d_hz: 20.0, target_hz: 20.0}
      rate_feedback_hz: 20.0
      scale: 1.0
      output_hz: 0.0
    identified:
      notes: ['assumed: the tilt plant fits poorly (held-out R² -4.980, the steady airborne time, first
          and second half); expected ≥ 0.9', 'the autopilot''s controller on an assumed plant, inertia
          scaled by mass^(5/3)']
      parameters: {ATC_ANG_RLL_P: 4.5, ATC_RAT_RLL_D: 0.0036, ATC_RAT_RLL_FF: 0.0, ATC_RAT_RLL_FLTD: 20.0,
        ATC_RAT_RLL_FLTE: 0.0, ATC_RAT_RLL_FLTT: 20.0, ATC_RAT_RLL_I: 0.135, ATC_RAT_RLL_P: 0.135, INS_GYRO_FILTER: 20.0}
  yaw:
    K_eq: 14.2462
    T_p: 0.0120353
    T_1: 0.495836
    tau: 0.00167989
    inertia_kg_m2: 0.0923557
    assumed: true
    controller:
      kind: cascade
      outer_p: 4.5
      rate: {P: 0.3, I: 0.02, error_hz: 2.5, d_hz: 20.0, target_hz: 20.0}
      rate_feedback_hz: 20.0
      scale: 1.0
      output_hz: 0.0
    identified:
      notes: ['K_eq fitted on the yaw controller''s output (ArduPilot''s PID_TUNING: each motor moves
          408.8 µs per unit of it)', 'T_p, tau, T_1 fitted from the motors'' PWM deviations to the yaw
          acceleration, spin ++-- measured', 'inertia assumed: scaled from the base QDrone''s by mass^(5/3);
          give --inertia-yaw to replace it']
      fit_r2: 0.99988
      holdout_r2: 0.999874
      fit_s: 16.0075
      holdout_s: 16.0
      windows: excitation repetitions 1 and 2
      parameters: {ATC_ANG_YAW_P: 4.5, ATC_RAT_YAW_D: 0.0, ATC_RAT_YAW_FF: 0.0, ATC_RAT_YAW_FLTD: 20.0,
        ATC_RAT_YAW_FLTE: 2.5, ATC_RAT_YAW_FLTT: 20.0, ATC_RAT_YAW_I: 0.02, ATC_RAT_YAW_P: 0.3, INS_GYRO_FILTER: 20.0}
streams: {attitude_hz: 250, local_position_ned_hz: 100, highres_imu_hz: 250, servo_output_raw_hz: 50,
  position_target_local_ned_hz: 50}
hold: {method: guided, time_s: 3.0}
release: {method: gripper, gripper_instance: 1}
safety:
  min_height_m: 1.0
  max_speed_m_s: 0.3
  max_tilt_deg: 15
  hover_settle_s: 2.0
  allowed_modes: [GUIDED, LOITER, POSHOLD, BRAKE, AUTO]
motors:
  spin: [ccw, ccw, cw, cw]
  pwm_min: 1000
  pwm_max: 2000
identification:
  tool: companion identify
  log: arducopter-sitl-quad.tlog
  rates_delivered_hz: {attitude: 248.152, local_position_ned: 99.293, highres_imu: 248.193, servo_output_raw: 99.294}
  pwm_per_unit_throttle: 746.397
  assumed: ['tilt: assumed: the tilt plant fits poorly (held-out R² -4.980, the steady airborne time,
      first and second half); expected ≥ 0.9']
