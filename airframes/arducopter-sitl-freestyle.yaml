# Made by `companion identify` from a flight log: the loops' plants fitted from the motors to the
# motion, their controllers read from the autopilot's parameters (each loop's 'identified'
# record says what came from where and how well it predicts a held-out part of the flight).
# Review the service's sections (streams, hold, release, safety) for your vehicle.
name: arducopter-sitl-freestyle
description: identified by companion identify from arducopter-sitl-freestyle.tlog (ardupilot, 4 motors)
autopilot: ardupilot
mass_kg: 0.8
loops:
  altitude:
    K_eq: 78.4532
    T_p: 0.0116948
    T_1: 5.57697
    tau: 0.00833787
    assumed: false
    controller:
      kind: cascade
      outer_p: 1.0
      rate: {P: 3.0, error_hz: 5.0, d_hz: 5.0}
      accel: {P: 0.2, I: 1.0, error_hz: 20.0, d_hz: 40.0, target_hz: 40.0}
      accel_feedback_hz: 15.0
      rate_feedback_hz: 0.0
      scale: 0.1
      output_hz: 2.0
    identified:
      notes: [K_eq = g / hover throttle 0.125 (MOT_THST_HOVER), the motors' hover PWM through ArduPilot's
          thrust curve gives 0.125, 'T_p, tau, T_1 fitted from the motors'' mean PWM to the vertical acceleration',
        controller read from 15 parameters, output filter 2 Hz from ArduCopter's code]
      fit_r2: 0.998272
      holdout_r2: 0.998176
      fit_s: 19.0
      holdout_s: 16.0
      windows: excitation repetitions 1 and 2
      parameters: {INS_ACCEL_FILTER: 15.0, MOT_THST_HOVER: 0.125, PSC_ACCZ_D: 0.0, PSC_ACCZ_FF: 0.0, PSC_ACCZ_FLTD: 40.0,
        PSC_ACCZ_FLTE: 20.0, PSC_ACCZ_FLTT: 40.0, PSC_ACCZ_I: 1.0, PSC_ACCZ_P: 0.2, PSC_POSZ_P: 1.0, PSC_VELZ_D: 0.0,
        PSC_VELZ_FF: 0.0, PSC_VELZ_FLTD: 5.0, PSC_VELZ_FLTE: 5.0, PSC_VELZ_I: 0.0, PSC_VELZ_P: 3.0}
  tilt:
    K_eq: 40.0
    T_p: 0.0116948
    T_1: 0.25
    tau: 0.00833787
    inertia_kg_m2: 0.00689419
    assumed: true
    controller:
      kind: cascade
      outer_p: 15.0
      rate: {P: 0.048, I: 0.048, D: 0.0008, d_hz: 60.0, target_hz: 60.0}
      rate_feedback_hz: 120.0
      scale: 1.0
      output_hz: 0.0
    identified:
      notes: ['assumed: the tilt plant fits poorly (held-out R² -362.383, the steady airborne time, first
          and second half); expected ≥ 0.9', 'the autopilot''s controller on an assumed plant, inertia
          scaled by mass^(5/3)']
      parameters: {ATC_ANG_RLL_P: 15.0, ATC_RAT_RLL_D: 0.0008, ATC_RAT_RLL_FF: 0.0, ATC_RAT_RLL_FLTD: 60.0,
        ATC_RAT_RLL_FLTE: 0.0, ATC_RAT_RLL_FLTT: 60.0, ATC_RAT_RLL_I: 0.048, ATC_RAT_RLL_P: 0.048, INS_GYRO_FILTER: 120.0}
  yaw:
    K_eq: 26.4383
    T_p: 0.00250645
    T_1: 0.85716
    tau: 0.0
    inertia_kg_m2: 0.0102034
    assumed: true
    controller:
      kind: cascade
      outer_p: 10.0
      rate: {P: 0.5, I: 0.05, D: 0.01, error_hz: 2.0, d_hz: 60.0, target_hz: 60.0}
      rate_feedback_hz: 120.0
      scale: 1.0
      output_hz: 0.0
    identified:
      notes: ['K_eq fitted on the yaw controller''s output (ArduPilot''s PID_TUNING: each motor moves
          762.2 µs per unit of it)', 'T_p, tau, T_1 fitted from the motors'' PWM deviations to the yaw
          acceleration, spin ++-- measured', 'inertia assumed: scaled from the base QDrone''s by mass^(5/3);
          give --inertia-yaw to replace it']
      fit_r2: 0.997565
      holdout_r2: 0.997687
      fit_s: 16.005
      holdout_s: 15.995
      windows: excitation repetitions 1 and 2
      parameters: {ATC_ANG_YAW_P: 10.0, ATC_RAT_YAW_D: 0.01, ATC_RAT_YAW_FF: 0.0, ATC_RAT_YAW_FLTD: 60.0,
        ATC_RAT_YAW_FLTE: 2.0, ATC_RAT_YAW_FLTT: 60.0, ATC_RAT_YAW_I: 0.05, ATC_RAT_YAW_P: 0.5, INS_GYRO_FILTER: 120.0}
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
  log: arducopter-sitl-freestyle.tlog
  rates_delivered_hz: {attitude: 248.135, local_position_ned: 99.2947, highres_imu: 248.176, servo_output_raw: 99.2944}
  pwm_per_unit_throttle: 1403.35
  assumed: ['tilt: assumed: the tilt plant fits poorly (held-out R² -362.383, the steady airborne time,
      first and second half); expected ≥ 0.9']
