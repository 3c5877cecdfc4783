# Made by `companion identify` from a flight log: the loops' plants fitted from the motors to the
# motion, their controllers read from the autopilot's parameters (each loop's 'identified'
# record says what came from where and how well it predicts a held-out part of the flight).
# Review the service's sections (streams, hold, release, safety) for your vehicle.
name: arducopter-sitl-callisto
description: identified by companion identify from arducopter-sitl-callisto.tlog (ardupilot, 8 motors)
autopilot: ardupilot
mass_kg: 32.5
loops:
  altitude:
    K_eq: 23.5357
    T_p: 0.00636642
    T_1: 10.6809
    tau: 0.0178902
    assumed: false
    controller:
      kind: cascade
      outer_p: 0.5
      rate: {P: 2.5, error_hz: 5.0, d_hz: 5.0}
      accel: {P: 0.5, I: 1.0, d_hz: 10.0, target_hz: 10.0}
      accel_feedback_hz: 10.0
      rate_feedback_hz: 0.0
      scale: 0.1
      output_hz: 2.0
    identified:
      notes: [K_eq = g / hover throttle 0.4167 (the hover PWM through the thrust curve), the motors' hover
          PWM through ArduPilot's thrust curve gives 0.417, 'MOT_HOVER_LEARN is 0: MOT_THST_HOVER = 0.5199999809265137
          is not learned in flight, the thrust curve''s value is used', 'T_p, tau, T_1 fitted from the
          motors'' mean PWM to the vertical acceleration', controller read from 14 parameters, output
          filter 2 Hz from ArduCopter's code]
      fit_r2: 0.996831
      holdout_r2: 0.978672
      fit_s: 19.0
      holdout_s: 16.0
      windows: excitation repetitions 1 and 2
      parameters: {INS_ACCEL_FILTER: 10.0, PSC_ACCZ_D: 0.0, PSC_ACCZ_FF: 0.0, PSC_ACCZ_FLTD: 10.0, PSC_ACCZ_FLTE: 0.0,
        PSC_ACCZ_FLTT: 10.0, PSC_ACCZ_I: 1.0, PSC_ACCZ_P: 0.5, PSC_POSZ_P: 0.5, PSC_VELZ_D: 0.0, PSC_VELZ_FF: 0.0,
        PSC_VELZ_FLTD: 5.0, PSC_VELZ_FLTE: 5.0, PSC_VELZ_I: 0.0, PSC_VELZ_P: 2.5}
  tilt:
    K_eq: 40.0
    T_p: 0.00636642
    T_1: 0.25
    tau: 0.0178902
    inertia_kg_m2: 3.30983
    assumed: true
    controller:
      kind: cascade
      outer_p: 7.0
      rate: {P: 0.455, I: 0.455, D: 0.00375, d_hz: 10.0, target_hz: 20.0}
      rate_feedback_hz: 20.0
      scale: 1.0
      output_hz: 0.0
    identified:
      notes: ['assumed: the tilt plant fits poorly (held-out R² 0.710, the steady airborne time, first
          and second half); expected ≥ 0.9', 'the autopilot''s controller on an assumed plant, inertia
          scaled by mass^(5/3)']
      parameters: {ATC_ANG_RLL_P: 7.0, ATC_RAT_RLL_D: 0.00375, ATC_RAT_RLL_FF: 0.0, ATC_RAT_RLL_FLTD: 10.0,
        ATC_RAT_RLL_FLTE: 0.0, ATC_RAT_RLL_FLTT: 20.0, ATC_RAT_RLL_I: 0.455, ATC_RAT_RLL_P: 0.455, INS_GYRO_FILTER: 20.0}
  yaw:
    K_eq: 3.67113
    T_p: 0.00843077
    T_1: 1.35996
    tau: 0.00649115
    inertia_kg_m2: 4.89855
    assumed: true
    controller:
      kind: cascade
      outer_p: 5.0
      rate: {P: 0.5, I: 0.05, D: 0.5, error_hz: 10.0, d_hz: 20.0, target_hz: 20.0}
      rate_feedback_hz: 20.0
      scale: 1.0
      output_hz: 0.0
    identified:
      notes: ['K_eq fitted on the yaw controller''s output (ArduPilot''s PID_TUNING: each motor moves
          387.2 µs per unit of it)', 'T_p, tau, T_1 fitted from the motors'' PWM deviations to the yaw
          acceleration, spin +-+-+-+- measured', 'inertia assumed: scaled from the base QDrone''s by mass^(5/3);
          give --inertia-yaw to replace it']
      fit_r2: 0.999375
      holdout_r2: 0.999384
      fit_s: 16.0
      holdout_s: 16.0
      windows: excitation repetitions 1 and 2
      parameters: {ATC_ANG_YAW_P: 5.0, ATC_RAT_YAW_D: 0.5, ATC_RAT_YAW_FF: 0.0, ATC_RAT_YAW_FLTD: 20.0,
        ATC_RAT_YAW_FLTE: 10.0, ATC_RAT_YAW_FLTT: 20.0, ATC_RAT_YAW_I: 0.05, ATC_RAT_YAW_P: 0.5, INS_GYRO_FILTER: 20.0}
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
  spin: [ccw, cw, ccw, cw, ccw, cw, ccw, cw]
  pwm_min: 1000
  pwm_max: 1940
identification:
  tool: companion identify
  log: arducopter-sitl-callisto.tlog
  rates_delivered_hz: {attitude: 248.142, local_position_ned: 99.2946, highres_imu: 248.182, servo_output_raw: 99.2955}
  pwm_per_unit_throttle: 741.07
  assumed: ['tilt: assumed: the tilt plant fits poorly (held-out R² 0.710, the steady airborne time, first
      and second half); expected ≥ 0.9']
