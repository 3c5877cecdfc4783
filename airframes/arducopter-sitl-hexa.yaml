# Made by `companion identify` from a flight log: the loops' plants fitted from the motors to the
# motion, their controllers read from the autopilot's parameters (each loop's 'identified'
# record says what came from where and how well it predicts a held-out part of the flight).
# Review the service's sections (streams, hold, release, safety) for your vehicle.
name: arducopter-sitl-hexa
description: identified by companion identify from arducopter-sitl-hexa.tlog (ardupilot, 6 motors)
autopilot: ardupilot
mass_kg: 3.0
loops:
  altitude:
    K_eq: 25.1453
    T_p: 0.00778855
    T_1: 3.70042
    tau: 0.00658754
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
      fit_r2: 0.999755
      holdout_r2: 0.999764
      fit_s: 19.005
      holdout_s: 15.995
      windows: excitation repetitions 1 and 2
      parameters: {INS_ACCEL_FILTER: 20.0, MOT_THST_HOVER: 0.39, PSC_ACCZ_D: 0.0, PSC_ACCZ_FF: 0.0, PSC_ACCZ_FLTD: 0.0,
        PSC_ACCZ_FLTE: 20.0, PSC_ACCZ_FLTT: 0.0, PSC_ACCZ_I: 1.0, PSC_ACCZ_P: 0.5, PSC_POSZ_P: 1.0, PSC_VELZ_D: 0.0,
        PSC_VELZ_FF: 0.0, PSC_VELZ_FLTD: 5.0, PSC_VELZ_FLTE: 5.0, PSC_VELZ_I: 0.0, PSC_VELZ_P: 5.0}
  tilt:
    K_eq: 40.0
    T_p: 0.00778855
    T_1: 0.25
    tau: 0.00658754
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
      notes: ['assumed: the tilt plant fits poorly (held-out R² -46.441, the steady airborne time, first
          and second half); expected ≥ 0.9', 'the autopilot''s controller on an assumed plant, inertia
          scaled by mass^(5/3)']
      parameters: {ATC_ANG_RLL_P: 4.5, ATC_RAT_RLL_D: 0.0036, ATC_RAT_RLL_FF: 0.0, ATC_RAT_RLL_FLTD: 20.0,
        ATC_RAT_RLL_FLTE: 0.0, ATC_RAT_RLL_FLTT: 20.0, ATC_RAT_RLL_I: 0.135, ATC_RAT_RLL_P: 0.135, INS_GYRO_FILTER: 20.0}
  yaw:
    K_eq: 14.2257
    T_p: 0.012356
    T_1: 0.496426
    tau: 0.00122279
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
          408.3 µs per unit of it)', 'T_p, tau, T_1 fitted from the motors'' PWM deviations to the yaw
          acceleration, spin -+-++- measured', 'inertia assumed: scaled from the base QDrone''s by mass^(5/3);
          give --inertia-yaw to replace it']
      fit_r2: 0.999871
      holdout_r2: 0.999886
      fit_s: 16.0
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
  spin: [cw, ccw, cw, ccw, ccw, cw]
  pwm_min: 1000
  pwm_max: 2000
identification:
  tool: companion identify
  log: arducopter-sitl-hexa.tlog
  rates_delivered_hz: {attitude: 248.134, local_position_ned: 99.2942, highres_imu: 248.174, servo_output_raw: 99.2938}
  pwm_per_unit_throttle: 746.74
  assumed: ['tilt: assumed: the tilt plant fits poorly (held-out R² -46.441, the steady airborne time,
      first and second half); expected ≥ 0.9']
