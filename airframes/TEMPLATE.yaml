# Airframe profile template. Copy it to airframes/<your-airframe>.yaml, replace every value,
# then run `companion check airframes/<your-airframe>.yaml`. Every key is required unless it
# says "optional"; an unknown key is an error (a typo must not silently fall back to a default).
name: my-airframe                # short identifier, used in logs and model cards
description: what it is          # optional, free text
autopilot: px4                   # px4 | ardupilot | auto (auto: read it from the HEARTBEAT)
mass_kg: 1.5                     # measured take-off mass with the payload, on a scale (0.01–1000)

# The loops. The way to fill them for a drone on ArduPilot (or PX4): hover it, weigh it, and let
#   companion identify --connection tcp:127.0.0.1:5762 --out airframes/my-airframe.yaml --mass-kg 1.5
# fly a small excitation (±10 cm, ±10°), read the controller's gains from the autopilot's
# parameters and fit the plant from the motors to the motion; or identify from a logged flight
# with such an excitation and the parameters in it: companion identify FLIGHT.tlog --out ... .
# It writes every loop in the cascade form below, each number's source and its fit on a held-out
# part of the flight (docs/identify.md). By hand, either form:
#
# (1) The autopilot's own cascade (what companion identify writes):
#   altitude:
#     K_eq: 25.1       # m/s² per unit of the controller's output (ArduPilot: throttle; g / hover throttle)
#     T_p: 0.008       # propulsion time constant (s), fitted from the motors to the acceleration
#     T_1: 3.7         # drag time constant (s)
#     tau: 0.006       # delay (s)
#     assumed: false
#     controller:      # e = x_ref − x → u:  r* = outer_p e;  y = rate(r*, ẋ);  u0 = accel(y, ẍ);  u = scale F_o u0
#       kind: cascade
#       outer_p: 1.0                                        # PSC_POSZ_P / MPC_Z_P / ATC_ANG_YAW_P (1/s)
#       rate: {P: 5.0, I: 0.0, D: 0.0, error_hz: 5.0, d_hz: 5.0}   # PSC_VELZ_* / MPC_Z_VEL_*_ACC / ATC_RAT_YAW_*
#       accel: {P: 0.5, I: 1.0, error_hz: 20.0}             # optional: ArduPilot's PSC_ACCZ_*
#       accel_feedback_hz: 20.0                             # with accel only: INS_ACCEL_FILTER
#       rate_feedback_hz: 0.0                               # the rate's feedback filter (yaw: INS_GYRO_FILTER)
#       scale: 0.1                                          # output units per the stage's (ArduPilot altitude:
#                                                           #   0.001 throttle per cm/s² = 0.1 per m/s²)
#       output_hz: 2.0                                      # low-pass on the output (ArduCopter's throttle filter)
#     # optional in each PID: I, D, error_hz (FLTE), d_hz (FLTD), target_hz (FLTT), ff (FF); 0 = off
#     identified: {...}  # optional, free-form: what companion identify measured (kept as written)
#
# (2) The paper's PD loop (the shipped QDrone and F550 profiles):
# Each loop follows the model of paper section 2:
#   M x'' = f − (M / T_1) x' + F_ext,   T_p f' + f = K_p u(t − tau),   u = K_c e + K_d e'
# with K_p = K_eq · M (paper §3.2: K_eq = K_p / m): K_eq is the acceleration (m/s², or rad/s²)
# per unit of controller output.
#   K_c, K_d     your autopilot's PD gains for this loop, in the same units as u
#                (e.g. the gains DNN-MRFT tuned, or your autopilot's P and D parameters scaled)
#   K_eq, T_p, T_1, tau
#                identified with DNN-MRFT (paper §2.4) or another relay / step identification:
#                T_p propulsion time constant (s), T_1 drag time constant (s), tau total loop
#                delay (s): propulsion, sensors, filters and code together.
#                Units: K_eq is acceleration per unit of u (K_p / M). DNN-MRFT reports the loop
#                as K e^(−tau s) / (s (T_1 s + 1)(T_p s + 1)); in this model that K is
#                K_eq · T_1, so enter K_eq = K / T_1 (see docs/tid.md).
#   assumed      true when the numbers were chosen rather than identified: say so honestly;
#                the TID transform of that loop is then only as good as the guess
# The altitude loop's inertia is mass_kg; tilt and yaw carry their own moment of inertia
# (inertia_kg_m2), from CAD or a bifilar pendulum test.
# Accepted ranges: K_c, K_d, K_eq in (0, 1e6] (K_d > 0: the model is a PD loop); T_p, T_1 in
# [0.001, 100] s; tau in [0, 1] s; inertia_kg_m2 in [1e-6, 100] kg·m². Write exponents with a
# dot and a sign (5.0e-1, 1.5e+3): YAML reads 5e-1 as text.
# Loading checks that each loop, with its controller, is a stable closed loop.
loops:
  altitude: {K_c: 30.0, K_d: 8.0, K_eq: 0.4, T_p: 0.05, T_1: 0.25, tau: 0.03, assumed: false}
  tilt: {K_c: 5.0, K_d: 0.8, K_eq: 30.0, T_p: 0.05, T_1: 0.2, tau: 0.015,
         inertia_kg_m2: 0.02, assumed: true}
  yaw: {K_c: 2.0, K_d: 0.3, K_eq: 10.0, T_p: 0.05, T_1: 0.1, tau: 0.015,
        inertia_kg_m2: 0.04, assumed: true}

# Message rates to ask the autopilot for (Hz) with MAV_CMD_SET_MESSAGE_INTERVAL. The three
# first are needed, 10 to 2000 Hz (the aligner treats samples more than 0.25 s apart as a gap);
# the last two are 0 (off) or 1 to 2000 Hz. The TID runs at its own rate (1 kHz by default):
# slower streams are interpolated onto it.
streams:
  attitude_hz: 100
  local_position_ned_hz: 50
  highres_imu_hz: 250
  servo_output_raw_hz: 50          # motor outputs: the SYT yaw-loop feature
  position_target_local_ned_hz: 10 # z_ref where the autopilot streams it

# How the vehicle holds position once a hand is detected, and for how long before control goes
# back to the previous mode. px4: auto (HEARTBEAT decides) | loiter (AUTO.LOITER) | reposition
# (MAV_CMD_DO_REPOSITION) | offboard (setpoint stream). ardupilot: auto | loiter | brake | guided
# (one SET_POSITION_TARGET_LOCAL_NED at the start of the interaction).
hold: {method: loiter, time_s: 3.0}

# How the payload is released. One of:
#   {method: gripper, gripper_instance: 1}                         MAV_CMD_DO_GRIPPER
#   {method: servo, servo: 9, pwm_closed: 1100, pwm_open: 1900}    MAV_CMD_DO_SET_SERVO
#   {method: dynamixel, port: /dev/ttyUSB0, baud: 1000000, dynamixel_id: 1,
#    position_closed: 512, position_open: 200}                     a servo on the companion
release: {method: gripper, gripper_instance: 1}

# The release gate: nothing is released outside these limits.
safety:
  min_height_m: 1.0       # above the take-off point
  max_speed_m_s: 0.3      # horizontal and vertical speed while waiting for a hand
  max_tilt_deg: 15        # tilt of the body z axis
  hover_settle_s: 2.0     # time inside the limits before the drone counts as hovering
  allowed_modes: [POSCTL, OFFBOARD, AUTO.LOITER, AUTO.MISSION]   # autopilot's own mode names

# Motor outputs in SERVO_OUTPUT_RAW channel order: ccw (counter-clockwise seen from above) or
# cw. Used for the yaw-loop feature: Σ spin_i · (pwm_i − pwm_min) / (pwm_max − pwm_min), with
# ccw = +1. As many cw as ccw.
motors:
  spin: [ccw, cw, ccw, cw]
  pwm_min: 1000
  pwm_max: 2000
