"""The simulated vehicle: four identified loops (paper §2) coupled through thrust and attitude.

Each loop (altitude; roll and pitch, both the profile's ``tilt`` loop; yaw) is exactly the model
of :mod:`companion.loopmodel`::

    M ẍ = f − (M / T_1) ẋ + F_ext,   T_p ḟ + f = K_p u(t − τ),   u = K_c e + K_d ė,  e = x_ref − x

with ``M`` the mass (altitude) or the loop's moment of inertia (tilt, yaw) and ``K_p = K_eq · M``.
The linear part of each loop, state ``[x, ẋ, f]`` and inputs ``[u(t − τ), F_ext]``, is
discretised once, exactly (zero-order hold; the prescribed part of the altitude force also
with a first-order hold, as :func:`scipy.signal.lsim` treats its input). The PD controller runs
every step on the current state; the delay is the history of ``u`` read ``τ · rate`` samples
back with linear interpolation of the fraction.

Couplings, evaluated every step from the current state: the total thrust ``M g + f_alt`` acts
along the body z axis, so tilt lowers its vertical part and produces horizontal acceleration;
a position-hold outer loop (PID, about 1 rad/s) turns horizontal position error into roll and
pitch references (rotated by yaw, limited to ``max_tilt_ref_deg``); horizontal rotor drag and
quadratic body drag act on the velocity relative to the air; the altitude loop's own drag acts
on the vertical velocity relative to the air (in still air: exactly the loop model); forces
and torques from people (a spring–damper arm at the payload point, see
:mod:`companion.sim.people`) and from disturbances (prescribed arrays, see
:mod:`companion.sim.disturbances`).

Frames: positions, velocities, accelerations and forces are NED; torques are FRD body; the
altitude loop's ``x`` is the height (paper frame, z up) = −z_ned. Roll, pitch and yaw are ZYX
Euler angles; each attitude loop acts on its Euler angle (small-angle decoupling, as the
paper's identified loops do).

``linear=True`` is the paper's linear model (eq. 14's assumptions) for the altitude loop alone:
no drag, no delay, a continuous PD controller (the closed loop is discretised exactly, so the
response to a prescribed force matches ``lsim`` of −(T_p s + 1)/Z(s) to rounding), no thrust
coupling; attitude and horizontal position stay at their hover values.

The step loop is plain Python floats (the per-step state is a handful of scalars); everything
that does not depend on the state is computed before it with numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import expm

from companion.frames import GRAVITY
from companion.profile import Loop, Motors, Profile

Array = NDArray[np.float64]
# a contact's arm as the step loop reads it: k0, pull_only, stiffness, damping, yaw stiffness,
# yaw damping, then per sample the hand's offset (n, e, d) and velocity (n, e, d), its yaw and
# yaw rate, the grip
_Hand = tuple[int, bool, float, float, float, float, list[float], list[float], list[float],
              list[float], list[float], list[float], list[float], list[float], list[float]]

__all__ = [
    "Contact",
    "Forcing",
    "LoopCoefficients",
    "Truth",
    "VehicleConfig",
    "arm_length",
    "discretise",
    "drag_area",
    "motor_angles",
    "motor_commands",
    "simulate_vehicle",
]


@dataclass(frozen=True, slots=True)
class VehicleConfig:
    """The parts of the vehicle that no profile identifies (chosen, documented values).

    ``rotor_drag_per_s`` is the horizontal linear drag divided by the mass, on the velocity
    relative to the air (rotor drag; about 0.3–0.5 1/s for small multirotors). ``drag_area_m2``
    is C_d·A of the body for the quadratic drag; ``None`` scales 0.02 m² at 1 kg by
    mass^(2/3). ``arm_length_m`` (centre to motor) ``None`` is 0.16 m · (mass / 1 kg)^(1/3).
    """

    hover_height_m: float = 1.5
    position_kp: float = 1.0  # 1/s²: outer loop, acceleration per metre of position error
    position_kd: float = 1.6  # 1/s: per m/s of velocity error
    position_ki: float = 0.5  # 1/s³: the integral that trims out steady wind
    position_i_limit: float = 3.0  # m/s², largest integral action
    max_tilt_ref_deg: float = 15.0
    rotor_drag_per_s: float = 0.25
    drag_area_m2: float | None = None
    air_density: float = 1.225
    payload_offset_m: float = 0.12  # payload attachment point below the centre of gravity
    arm_length_m: float | None = None
    hover_throttle: float = 0.55  # motor command (0..1) at hover


@dataclass(frozen=True, slots=True)
class Contact:
    """A hand holding the payload over samples ``[k0, k1)`` (see :mod:`companion.sim.people`).

    The arm is a spring–damper (paper §3, eq. 13) between the hand and the payload point:
    ``F = grip · (K (p_h − p) + b (v_h − v))`` and, for a twisting grip, the yaw torque
    ``τ = grip · (K_ψ (ψ_h − ψ) + b_ψ (ψ̇_h − ψ̇))``. The hand starts where the payload point is
    at ``k0`` (no force at the grab) and moves by ``hand_ned`` (m, NED, relative to the grab)
    and ``hand_yaw`` (rad); ``grip`` (0..1) fades the arm in and out. With ``pull_only`` the
    vertical force is never upward (a hand pulling a hanging payload cannot push it).
    """

    k0: int
    k1: int
    stiffness: float  # N/m
    damping: float  # N·s/m
    yaw_stiffness: float  # N·m/rad
    yaw_damping: float  # N·m·s/rad
    hand_ned: Array  # (k1 − k0, 3)
    hand_vel_ned: Array  # (k1 − k0, 3)
    hand_yaw: Array  # (k1 − k0,)
    hand_yaw_rate: Array  # (k1 − k0,)
    grip: Array  # (k1 − k0,)
    pull_only: bool = False  # the hand can pull the payload down but not push it up
    # the "force" human model: the arm's force (NED) and yaw torque prescribed, no feedback
    force_ned: Array | None = None  # (k1 − k0, 3)
    torque_yaw: Array | None = None  # (k1 − k0,)


@dataclass(frozen=True, slots=True)
class Forcing:
    """Everything that acts on the vehicle, sampled on the simulation grid (``n`` samples).

    ``force_ned`` (N, at the centre of gravity) and ``torque_frd`` (N·m) are prescribed;
    ``wind_ned`` is the air velocity (m/s); ``ref_ned``/``ref_vel_ned`` the position reference
    and its rate (NED; the altitude loop's reference is −ref_ned[:, 2]); ``yaw_ref`` (rad);
    ``u_noise`` what the controllers add to their outputs because they act on noisy estimates
    (not in the linear model).
    """

    force_ned: Array  # (n, 3)
    torque_frd: Array  # (n, 3)
    wind_ned: Array  # (n, 3)
    ref_ned: Array  # (n, 3)
    ref_vel_ned: Array  # (n, 3)
    yaw_ref: float
    contacts: tuple[Contact, ...] = ()
    u_noise: Array | None = None  # (n, 4) added to u (altitude, roll, pitch, yaw): sensor noise

    @property
    def n(self) -> int:
        return int(self.force_ned.shape[0])


@dataclass(frozen=True, slots=True)
class Truth:
    """The true state at every simulation step (arrays of length ``n``; vectors ``(n, 3)``).

    ``acc_ned`` is the inertial acceleration (gravity not included); ``euler_rate`` the Euler
    angle rates and ``body_rate`` the FRD body rates (p, q, r); ``u`` the four controller
    outputs (columns altitude, roll, pitch, yaw); ``motors`` the motor commands 0..1 in
    SERVO_OUTPUT_RAW order; ``z_ref`` the altitude reference in the paper frame (up), and
    ``ref_ned``/``ref_vel_ned`` the whole position reference;
    ``force_ned``/``torque_frd`` the external forces of people and disturbances (drag not
    included) and ``hand_force_ned`` the part of the force that came from a hand.
    """

    t: Array
    pos_ned: Array
    vel_ned: Array
    acc_ned: Array
    euler: Array  # (n, 3) roll, pitch, yaw (yaw not wrapped)
    euler_rate: Array
    body_rate: Array
    u: Array  # (n, 4)
    motors: Array  # (n, n_motors)
    z_ref: Array
    ref_ned: Array  # (n, 3) position reference, NED
    ref_vel_ned: Array
    force_ned: Array
    torque_frd: Array
    hand_force_ned: Array

    @property
    def e_z(self) -> Array:
        """Altitude error of the paper, z_ref − z with z up (m)."""
        return np.asarray(self.z_ref + self.pos_ned[:, 2], dtype=np.float64)

    @property
    def tilt(self) -> Array:
        """Angle of the body z axis from the vertical, η (rad)."""
        phi, theta = self.euler[:, 0], self.euler[:, 1]
        return np.asarray(np.arccos(np.clip(np.cos(phi) * np.cos(theta), -1.0, 1.0)), dtype=np.float64)


@dataclass(frozen=True, slots=True)
class LoopCoefficients:
    """One loop discretised: ``s' = Φ s + g_u v + g_f F + g_s ΔF`` with ``s = [x, ẋ, f]``.

    ``v`` is the delayed controller output (or, for the closed linear loop, the reference drive
    ``K_c x_ref + K_d ẋ_ref``); ``F`` the external force held over the step and ``ΔF`` the
    change of its prescribed part over the step (first-order hold). ``delay_samples`` is
    τ · rate; ``drag`` is 1/T_1 as used (0 in the linear model).
    """

    phi: tuple[tuple[float, float, float], ...]
    g_u: tuple[float, float, float]
    g_f: tuple[float, float, float]
    g_s: tuple[float, float, float]
    delay_samples: float
    drag: float


def discretise(loop: Loop, dt: float, *, linear: bool = False) -> LoopCoefficients:
    """Exact discretisation of one loop over a step ``dt`` (s).

    ``linear=False``: the open loop with drag; the controller and the delay are applied
    outside, once per step. ``linear=True``: no drag, no delay, and the PD controller inside
    the matrix (a continuous controller), the paper's linear model.
    """
    m = loop.inertia
    drag = 0.0 if linear else 1.0 / loop.T_1
    a = np.array([[0.0, 1.0, 0.0], [0.0, -drag, 1.0 / m], [0.0, 0.0, -1.0 / loop.T_p]])
    b_u = np.array([0.0, 0.0, loop.K_p / loop.T_p])
    if linear:
        a = a - np.outer(b_u, [loop.K_c, loop.K_d, 0.0])
    b = np.stack([b_u, np.array([0.0, 1.0 / m, 0.0])], axis=1)  # inputs [v, F]
    # augmented matrix: x' = A x + B w, w' = w_dot, w_dot' = 0 → ZOH and FOH terms at once
    big = np.zeros((7, 7))
    big[:3, :3] = a
    big[:3, 3:5] = b
    big[3:5, 5:7] = np.eye(2)
    e = expm(big * dt)
    phi = e[:3, :3]
    g0 = e[:3, 3:5]
    g1 = e[:3, 5:7] / dt  # per unit change of the input over the step
    return LoopCoefficients(
        phi=tuple((float(r[0]), float(r[1]), float(r[2])) for r in phi),
        g_u=(float(g0[0, 0]), float(g0[1, 0]), float(g0[2, 0])),
        g_f=(float(g0[0, 1]), float(g0[1, 1]), float(g0[2, 1])),
        g_s=(float(g1[0, 1]), float(g1[1, 1]), float(g1[2, 1])),
        delay_samples=0.0 if linear else loop.tau / dt,
        drag=drag,
    )


def arm_length(profile: Profile, config: VehicleConfig) -> float:
    """Centre-to-motor distance (m) used for the mixer and for torques of off-centre forces."""
    if config.arm_length_m is not None:
        return config.arm_length_m
    return 0.16 * float(profile.mass_kg ** (1.0 / 3.0))


def drag_area(profile: Profile, config: VehicleConfig) -> float:
    """C_d·A (m²) of the body for the quadratic drag."""
    if config.drag_area_m2 is not None:
        return config.drag_area_m2
    return 0.02 * float(profile.mass_kg ** (2.0 / 3.0))


def motor_angles(motors: Motors) -> Array:
    """Arm angle of each motor output (rad, from the body x axis towards y), X layout.

    Propellers of one spin sit on every other arm, so the i-th ``ccw`` output takes arm 2i
    and the i-th ``cw`` output arm 2i + 1 of ``n`` arms spaced evenly from 180°/n.
    """
    n = len(motors.spin)
    angles = np.empty(n)
    ccw = cw = 0
    for i, s in enumerate(motors.spin):
        if s > 0:
            slot, ccw = 2 * ccw, ccw + 1
        else:
            slot, cw = 2 * cw + 1, cw + 1
        angles[i] = math.pi / n + 2.0 * math.pi * slot / n
    return angles


def motor_commands(profile: Profile, config: VehicleConfig, u: Array, trim: Array) -> Array:
    """Mix the four controller outputs into motor commands 0..1, shape (n, n_motors).

    Thrust: ``h (1 + K_p,alt u_alt / (M g))`` per motor (commands proportional to thrust,
    ``h`` the hover command); roll and pitch: the torque ``K_p,tilt u`` shared over the arms;
    yaw: ``spin_i · u_yaw / n`` on motor i, so Σ spin_i · command_i gives back the yaw-loop
    output (the SYT feature); ``trim`` is each motor's own offset at hover.
    """
    loops = profile.loops
    h = config.hover_throttle
    mg = profile.mass_kg * GRAVITY
    ang = motor_angles(profile.motors)
    spin = np.asarray(profile.motors.spin, dtype=np.float64)
    n_m = len(spin)
    k_t = h * loops.altitude.K_p / mg
    k_rp = 2.0 * h * loops.tilt.K_p / (arm_length(profile, config) * mg)
    cmd = (
        h
        + trim[None, :]
        + k_t * u[:, 0:1]
        + k_rp * (-np.sin(ang)[None, :] * u[:, 1:2] + np.cos(ang)[None, :] * u[:, 2:3])
        + spin[None, :] * u[:, 3:4] / n_m
    )
    return np.asarray(np.clip(cmd, 0.0, 1.0), dtype=np.float64)


def simulate_vehicle(
    profile: Profile,
    forcing: Forcing,
    *,
    rate_hz: float = 1000.0,
    linear: bool = False,
    config: VehicleConfig | None = None,
    motor_trim: Array | None = None,
    discard: int = 0,
) -> Truth:
    """Step the vehicle over the forcing's ``n`` samples at ``rate_hz``, from hover at rest.

    The first ``discard`` samples (a warm-up) are left out of the returned truth, whose time
    then starts at 0 with sample ``discard``. ``motor_trim`` is each motor's command offset.
    """
    cfg = config if config is not None else VehicleConfig()
    cascades = [name for name in ("altitude", "tilt", "yaw")
                if not getattr(profile.loops, name).is_pd]
    if cascades:
        raise ValueError(
            f"{profile.name}: the simulator flies the paper's PD loops, and this profile's "
            f"{', '.join(cascades)} loop(s) are an autopilot's cascade; fly it on its SITL or its "
            f"own autopilot instead")
    n = forcing.n
    dt = 1.0 / rate_hz
    loops = profile.loops
    mass = profile.mass_kg
    mg = mass * GRAVITY
    alt = discretise(loops.altitude, dt, linear=linear)
    til = discretise(loops.tilt, dt, linear=linear)
    yaw = discretise(loops.yaw, dt, linear=linear)

    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = alt.phi
    au0, au1, au2 = alt.g_u
    af0, af1, af2 = alt.g_f
    as0, as1, as2 = alt.g_s
    (t00, t01, t02), (t10, t11, t12), (t20, t21, t22) = til.phi
    tu0, tu1, tu2 = til.g_u
    tf0, tf1, tf2 = til.g_f
    (y00, y01, y02), (y10, y11, y12), (y20, y21, y22) = yaw.phi
    yu0, yu1, yu2 = yaw.g_u
    yf0, yf1, yf2 = yaw.g_f
    kca, kda = loops.altitude.K_c, loops.altitude.K_d
    kct, kdt = loops.tilt.K_c, loops.tilt.K_d
    kcy, kdy = loops.yaw.K_c, loops.yaw.K_d
    drag_alt = alt.drag * mass  # M / T_1, N per m/s (0 when linear)
    alt_drag = alt.drag

    # delay: u history with a zero (hover) prefix; u(t_k − τ) between two stored samples
    pad = int(max(alt.delay_samples, til.delay_samples, yaw.delay_samples)) + 2
    da_i, da_f = int(alt.delay_samples), alt.delay_samples - int(alt.delay_samples)
    dt_i, dt_f = int(til.delay_samples), til.delay_samples - int(til.delay_samples)
    dy_i, dy_f = int(yaw.delay_samples), yaw.delay_samples - int(yaw.delay_samples)
    hist_a = [0.0] * pad
    hist_r = [0.0] * pad
    hist_p = [0.0] * pad
    hist_y = [0.0] * pad

    # prescribed inputs as Python floats (fast scalar access)
    fn_l, fe_l, fd_l = (forcing.force_ned[:, i].tolist() for i in range(3))
    fd_l.append(fd_l[-1] if fd_l else 0.0)  # one more sample for the first-order hold
    tx_l, ty_l, tz_l = (forcing.torque_frd[:, i].tolist() for i in range(3))
    wn_l, we_l, wd_l = (forcing.wind_ned[:, i].tolist() for i in range(3))
    rn_l, re_l, rd_l = (forcing.ref_ned[:, i].tolist() for i in range(3))
    vrn_l, vre_l, vrd_l = (forcing.ref_vel_ned[:, i].tolist() for i in range(3))
    psi_ref = forcing.yaw_ref
    noise = forcing.u_noise if forcing.u_noise is not None and not linear else np.zeros((n, 4))
    na_l, nr_l, np_l, ny_l = (noise[:, i].tolist() for i in range(4))
    active = [-1] * n
    for ci, c in enumerate(forcing.contacts):
        for k in range(max(0, c.k0), min(n, c.k1)):
            active[k] = ci
    hands: list[_Hand] = [
        (c.k0, c.pull_only, c.stiffness, c.damping, c.yaw_stiffness, c.yaw_damping,
         c.hand_ned[:, 0].tolist(), c.hand_ned[:, 1].tolist(), c.hand_ned[:, 2].tolist(),
         c.hand_vel_ned[:, 0].tolist(), c.hand_vel_ned[:, 1].tolist(), c.hand_vel_ned[:, 2].tolist(),
         c.hand_yaw.tolist(), c.hand_yaw_rate.tolist(), c.grip.tolist())
        for c in forcing.contacts
    ]
    prescribed = [
        None if c.force_ned is None else
        (*(c.force_ned[:, i].tolist() for i in range(3)),
         (c.torque_yaw if c.torque_yaw is not None else np.zeros(c.k1 - c.k0)).tolist())
        for c in forcing.contacts
    ]

    kp, kd, ki = cfg.position_kp, cfg.position_kd, cfg.position_ki
    i_lim = cfg.position_i_limit
    tilt_lim = math.radians(cfg.max_tilt_ref_deg)
    b_rotor = 0.0 if linear else cfg.rotor_drag_per_s * mass
    q_drag = 0.0 if linear else 0.5 * cfg.air_density * drag_area(profile, cfg)
    d_pay = cfg.payload_offset_m
    dt_ = dt
    g = GRAVITY
    cos, sin, atan, sqrt = math.cos, math.sin, math.atan, math.sqrt

    # state: position (n, e), height z (up) and rates; attitude loops [angle, rate, torque]
    pn, pe = float(rn_l[0]) if n else 0.0, float(re_l[0]) if n else 0.0
    z = -float(rd_l[0]) if n else cfg.hover_height_m
    vn = ve = vz = fa = 0.0
    phi = p_r = f_r = 0.0
    th = q_p = f_p = 0.0
    psi = psi_ref
    r_y = f_y = 0.0
    i_n = i_e = 0.0
    grab = (0.0, 0.0, 0.0, 0.0)
    grab_k = -1

    cols: list[list[float]] = [[] for _ in range(25)]
    (l_pn, l_pe, l_pd, l_vn, l_ve, l_vd, l_an, l_ae, l_ad, l_phi, l_th, l_psi, l_pr, l_qr,
     l_rr, l_zr, l_fn, l_fe, l_fd, l_tx, l_ty, l_tz, l_hn, l_he, l_hd) = cols
    a_pn, a_pe, a_pd = l_pn.append, l_pe.append, l_pd.append
    a_vn, a_ve, a_vd = l_vn.append, l_ve.append, l_vd.append
    a_an, a_ae, a_ad = l_an.append, l_ae.append, l_ad.append
    a_phi, a_th, a_psi = l_phi.append, l_th.append, l_psi.append
    a_pr, a_qr, a_rr = l_pr.append, l_qr.append, l_rr.append
    a_zr = l_zr.append
    a_fn, a_fe, a_fd = l_fn.append, l_fe.append, l_fd.append
    a_tx, a_ty, a_tz = l_tx.append, l_ty.append, l_tz.append
    a_hn, a_he, a_hd = l_hn.append, l_he.append, l_hd.append
    h_a, h_r, h_p, h_y = hist_a.append, hist_r.append, hist_p.append, hist_y.append

    for k in range(n):
        zr = -rd_l[k]
        vzr = -vrd_l[k]
        # ---- controllers (paper: u = K_c e + K_d ė), on the current state
        u_a = kca * (zr - z) + kda * (vzr - vz) + na_l[k]
        h_a(u_a)
        j = pad + k - da_i
        v_a = kca * zr + kda * vzr if linear else hist_a[j] + da_f * (hist_a[j - 1] - hist_a[j])
        if linear:
            u_r = u_p = u_y = 0.0
            h_r(0.0)
            h_p(0.0)
            h_y(0.0)
            cf = ct = cp = 1.0
            sf = st = sp = 0.0
            r13 = r23 = 0.0
            r33 = 1.0
        else:
            cf, sf = cos(phi), sin(phi)
            ct, st = cos(th), sin(th)
            cp, sp = cos(psi), sin(psi)
            r13 = cf * st * cp + sf * sp
            r23 = cf * st * sp - sf * cp
            r33 = cf * ct
            # position hold: PID on NED position → acceleration → tilt references
            en = rn_l[k] - pn
            ee = re_l[k] - pe
            i_n += en * dt_
            i_e += ee * dt_
            if ki * i_n > i_lim:
                i_n = i_lim / ki
            elif ki * i_n < -i_lim:
                i_n = -i_lim / ki
            if ki * i_e > i_lim:
                i_e = i_lim / ki
            elif ki * i_e < -i_lim:
                i_e = -i_lim / ki
            acn = kp * en + kd * (vrn_l[k] - vn) + ki * i_n
            ace = kp * ee + kd * (vre_l[k] - ve) + ki * i_e
            afw = cp * acn + sp * ace
            arg = -sp * acn + cp * ace
            th_ref = -atan(afw / g)
            phi_ref = atan(arg / g)
            if th_ref > tilt_lim:
                th_ref = tilt_lim
            elif th_ref < -tilt_lim:
                th_ref = -tilt_lim
            if phi_ref > tilt_lim:
                phi_ref = tilt_lim
            elif phi_ref < -tilt_lim:
                phi_ref = -tilt_lim
            u_r = kct * (phi_ref - phi) - kdt * p_r + nr_l[k]
            u_p = kct * (th_ref - th) - kdt * q_p + np_l[k]
            u_y = kcy * (psi_ref - psi) - kdy * r_y + ny_l[k]
            h_r(u_r)
            h_p(u_p)
            h_y(u_y)

        # ---- external forces (N, NED) and torques (N·m, FRD)
        fnk = fn_l[k]
        fek = fe_l[k]
        fdk = fd_l[k]
        txk = tx_l[k]
        tyk = ty_l[k]
        tzk = tz_l[k]
        hn = he = hd = 0.0
        ci = active[k]
        if ci >= 0:
            (k0, pull_only, kh, bh, kpsi, bpsi, xn, xe, xd, wvn, wve, wvd, hyaw, hyr, grip) = hands[ci]
            # payload point: d below the centre of gravity along the body z axis
            qn = pn + d_pay * r13
            qe = pe + d_pay * r23
            qd = -z + d_pay * r33
            if grab_k != k0:
                grab_k = k0
                grab = (qn, qe, qd, psi)
            j_h = k - k0
            gr = grip[j_h]
            pres = prescribed[ci]
            if pres is not None:  # the same force as on the base: no arm feedback
                hn, he, hd = pres[0][j_h], pres[1][j_h], pres[2][j_h]
            else:
                hn = gr * (kh * (grab[0] + xn[j_h] - qn) + bh * (wvn[j_h] - vn))
                he = gr * (kh * (grab[1] + xe[j_h] - qe) + bh * (wve[j_h] - ve))
                hd = gr * (kh * (grab[2] + xd[j_h] - qd) + bh * (wvd[j_h] + vz))
                if pull_only and hd < 0.0:
                    hd = 0.0
            # torque of the hand force at the payload point: r × F with r = (0, 0, d) FRD
            fbx = cp * hn + sp * he
            fby = -sp * hn + cp * he
            txk += -d_pay * fby
            tyk += d_pay * fbx
            if pres is not None:
                tzk += pres[3][j_h]
            else:
                tzk += gr * (kpsi * (grab[3] + hyaw[j_h] - psi) + bpsi * (hyr[j_h] - r_y))
            fnk += hn
            fek += he
            fdk += hd

        # ---- air: horizontal rotor drag, quadratic body drag, altitude drag on air-relative ż
        if linear:
            dan = dae = dad = 0.0
        else:
            ur_n = vn - wn_l[k]
            ur_e = ve - we_l[k]
            ur_d = -vz - wd_l[k]
            qs = -q_drag * sqrt(ur_n * ur_n + ur_e * ur_e + ur_d * ur_d)
            dan = -b_rotor * ur_n + qs * ur_n
            dae = -b_rotor * ur_e + qs * ur_e
            dad = qs * ur_d - drag_alt * wd_l[k]  # the loop's own −(M/T_1) ż is in Φ

        # ---- altitude loop: F_ext up = prescribed + hand + drag + thrust tilt coupling
        thrust = mg + fa
        f_up = -(fdk + dad) + thrust * (r33 - 1.0)
        slope = fd_l[k] - fd_l[k + 1]  # change of the prescribed upward force over the step
        acc_z = (fa + f_up) / mass - alt_drag * vz

        a_pn(pn)
        a_pe(pe)
        a_pd(-z)
        a_vn(vn)
        a_ve(ve)
        a_vd(-vz)
        a_ad(-acc_z)
        a_phi(phi)
        a_th(th)
        a_psi(psi)
        a_pr(p_r)
        a_qr(q_p)
        a_rr(r_y)
        a_zr(zr)
        a_fn(fnk)
        a_fe(fek)
        a_fd(fdk)
        a_tx(txk)
        a_ty(tyk)
        a_tz(tzk)
        a_hn(hn)
        a_he(he)
        a_hd(hd)

        z, vz, fa = (
            a00 * z + a01 * vz + a02 * fa + au0 * v_a + af0 * f_up + as0 * slope,
            a10 * z + a11 * vz + a12 * fa + au1 * v_a + af1 * f_up + as1 * slope,
            a20 * z + a21 * vz + a22 * fa + au2 * v_a + af2 * f_up + as2 * slope,
        )
        if linear:
            a_an(0.0)
            a_ae(0.0)
            continue

        # ---- horizontal translation (semi-implicit Euler; slow next to the step)
        acc_n = (-thrust * r13 + fnk + dan) / mass
        acc_e = (-thrust * r23 + fek + dae) / mass
        a_an(acc_n)
        a_ae(acc_e)
        vn += acc_n * dt_
        ve += acc_e * dt_
        pn += vn * dt_
        pe += ve * dt_

        # ---- attitude loops with the delayed controller outputs
        j = pad + k - dt_i
        v_r = hist_r[j] + dt_f * (hist_r[j - 1] - hist_r[j])
        v_p = hist_p[j] + dt_f * (hist_p[j - 1] - hist_p[j])
        j = pad + k - dy_i
        v_y = hist_y[j] + dy_f * (hist_y[j - 1] - hist_y[j])
        phi, p_r, f_r = (
            t00 * phi + t01 * p_r + t02 * f_r + tu0 * v_r + tf0 * txk,
            t10 * phi + t11 * p_r + t12 * f_r + tu1 * v_r + tf1 * txk,
            t20 * phi + t21 * p_r + t22 * f_r + tu2 * v_r + tf2 * txk,
        )
        th, q_p, f_p = (
            t00 * th + t01 * q_p + t02 * f_p + tu0 * v_p + tf0 * tyk,
            t10 * th + t11 * q_p + t12 * f_p + tu1 * v_p + tf1 * tyk,
            t20 * th + t21 * q_p + t22 * f_p + tu2 * v_p + tf2 * tyk,
        )
        psi, r_y, f_y = (
            y00 * psi + y01 * r_y + y02 * f_y + yu0 * v_y + yf0 * tzk,
            y10 * psi + y11 * r_y + y12 * f_y + yu1 * v_y + yf1 * tzk,
            y20 * psi + y21 * r_y + y22 * f_y + yu2 * v_y + yf2 * tzk,
        )

    t = np.arange(n - discard) / rate_hz

    def arr(x: list[float]) -> Array:
        return np.asarray(x[discard:], dtype=np.float64)

    euler = np.stack([arr(l_phi), arr(l_th), arr(l_psi)], axis=1)
    euler_rate = np.stack([arr(l_pr), arr(l_qr), arr(l_rr)], axis=1)
    u = np.stack([arr(hist_a[pad:]), arr(hist_r[pad:]), arr(hist_p[pad:]), arr(hist_y[pad:])], axis=1)
    trim = motor_trim if motor_trim is not None else np.zeros(len(profile.motors.spin))
    return Truth(
        t=t,
        pos_ned=np.stack([arr(l_pn), arr(l_pe), arr(l_pd)], axis=1),
        vel_ned=np.stack([arr(l_vn), arr(l_ve), arr(l_vd)], axis=1),
        acc_ned=np.stack([arr(l_an), arr(l_ae), arr(l_ad)], axis=1),
        euler=euler,
        euler_rate=euler_rate,
        body_rate=_body_rates(euler, euler_rate),
        u=u,
        motors=motor_commands(profile, cfg, u, trim),
        z_ref=arr(l_zr),
        ref_ned=np.array(forcing.ref_ned[discard:], dtype=np.float64),
        ref_vel_ned=np.array(forcing.ref_vel_ned[discard:], dtype=np.float64),
        force_ned=np.stack([arr(l_fn), arr(l_fe), arr(l_fd)], axis=1),
        torque_frd=np.stack([arr(l_tx), arr(l_ty), arr(l_tz)], axis=1),
        hand_force_ned=np.stack([arr(l_hn), arr(l_he), arr(l_hd)], axis=1),
    )


def _body_rates(euler: Array, rate: Array) -> Array:
    """FRD body rates (p, q, r) from ZYX Euler angles and their rates."""
    phi, theta = euler[:, 0], euler[:, 1]
    dphi, dtheta, dpsi = rate[:, 0], rate[:, 1], rate[:, 2]
    sf, cf, st, ct = np.sin(phi), np.cos(phi), np.sin(theta), np.cos(theta)
    p = dphi - st * dpsi
    q = cf * dtheta + sf * ct * dpsi
    r = -sf * dtheta + cf * ct * dpsi
    return np.stack([p, q, r], axis=1)
