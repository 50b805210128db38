"""Pose estimation: a Kalman filter on GPS fixes plus a compass heading channel.

Owns the rover's belief of where it is. Inputs are GPS fixes (position, and the receiver's
Doppler speed and course when it gives them) and compass headings, each with the time it
arrived on the injected clock. Output is a ``Pose`` with covariance, extrapolated to any
requested time.

Position: a constant-velocity Kalman filter (``companion.nav.kalman``) in the mission's local east-north frame,
state [e, n, ve, vn]. A fix measures position and velocity together. The receiver's fix is
``latency_s`` old when it arrives; it is moved forward along the estimated velocity before the
update. Single-frequency GPS error is mostly a slowly drifting bias that no filter can separate
from the truth; the process noise lets the estimate follow that drift while averaging the white
part of the noise away.

Innovation gate: a fix whose position innovation has a squared Mahalanobis distance above
``gate_chi2`` (2 degrees of freedom) is rejected and counted (multipath glitches of 10-30 m).
If fixes keep failing the gate for ``reacquire_after_s`` while agreeing with each other, the
receiver has genuinely moved on (re-acquisition with a new bias): the filter re-initialises there.

Position resets: when the receiver's solution gets better (to RTK float or fixed, GGA quality 5 or 4:
the corrections began or the ambiguities were fixed) the fix is taken as the position at once, its
covariance the fix's, as EKF3 resets its position. Each is a move of the estimate without the rover
moving, a correction of the error it had all along; ``take_position_reset`` gives their sum since last
asked (the vehicle passes it on to the follower, whose first leg starts at the believed position). A
standalone start followed by the first RTK fix was a 1-4 m sideways step on the first leg, driven back
to a line that started where the rover only believed it was. A re-acquisition is not one: its error may
have grown on the way (dead reckoning through a dropout).

Heading: the compass, corrected by a calibration bias that is learnt slowly from the GPS course
over ground while the rover drives straight and fast enough for the course to mean something.
With an IMU (``companion.nav.ahrs``) the heading is the AHRS's and ``on_yaw_rate`` gives the gyro's
turn rate: it replaces the rate differenced from compass readings (which decides when the bias may be
learnt), carries the heading forward from its reading to the pose's time, and is given in the pose
(``Pose.yaw_rate_dps``) for the follower's pivots. A rate older than ``GYRO_RATE_FRESH_S`` is not used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.nav.geo import LocalFrame, wrap_180_deg, wrap_360_deg
from companion.nav.kalman import KalmanFilter
from companion.param_decl import FLAG, INT8, REAL32, param

GYRO_RATE_FRESH_S = 0.5  # a gyro rate older than this is not used (the IMU stopped)
#: A receiver speed this much above what the rover coasts at: it moves whatever its motors do (a push).
PUSHED_SPEED_MPS = 0.3


@dataclass(frozen=True, slots=True)
class EstimatorConfig:
    """What the estimator assumes about the receiver and the rover. Every field is fed by the parameter
    declared beside it (``companion.param_decl``); receiver presets are sets of these parameters."""

    # white part of the receiver's position noise, per axis
    gps_pos_sigma_m: float = field(default=0.7, metadata=param(
        "GPS_POS_SIGMA", REAL32, 0.001, 50.0, "m", "estimator",
        "White part of the receiver's position noise, per axis (NEO-6M 0.7, RTK 0.015)."))
    gps_vel_sigma_mps: float = field(default=0.1, metadata=param(
        "GPS_VEL_SIGMA", REAL32, 0.001, 10.0, "m/s", "estimator",
        "Noise of the receiver's Doppler velocity, per axis."))
    # see docs/navigation.md: smooth the unobservable bias, do not chase it
    pos_drift_psd_m2_per_s: float = field(default=0.0002, metadata=param(
        "EST_DRIFT_PSD", REAL32, 0.0, 1.0, "m^2/s", "estimator",
        "Random-walk density of the position state: how fast the estimate follows the receiver's slowly "
        "drifting bias."))
    accel_psd_m2_per_s3: float = field(default=0.05, metadata=param(
        "EST_ACCEL_PSD", REAL32, 0.0001, 100.0, "m^2/s^3", "estimator",
        "Acceleration noise density of the constant-velocity model."))
    latency_s: float = field(default=0.1, metadata=param(
        "GPS_LATENCY", REAL32, 0.0, 2.0, "s", "estimator",
        "Age of a fix when it arrives; the fix is moved forward along the velocity by this much."))
    # 2 dof, p = 1e-4
    gate_chi2: float = field(default=18.4, metadata=param(
        "EST_GATE_CHI2", REAL32, 1.0, 1e9, "", "estimator",
        "Innovation gate: a fix whose squared Mahalanobis distance (2 dof) is above this is rejected as a "
        "glitch (18.4 is p = 1e-4)."))
    reacquire_after_s: float = field(default=3.0, metadata=param(
        "EST_REACQ_TIME", REAL32, 0.1, 60.0, "s", "estimator",
        "Fixes that keep failing the gate for this long while agreeing with each other re-initialise the "
        "filter there."))
    reacquire_agree_m: float = field(default=3.0, metadata=param(
        "EST_REACQ_DIST", REAL32, 0.01, 100.0, "m", "estimator",
        "How close consecutive gated-out fixes must be to count as agreeing."))
    # compass error left after averaging and bias learning
    nhc_heading_sigma_deg: float = field(default=1.5, metadata=param(
        "EST_NHC_HDG_SIG", REAL32, 0.01, 90.0, "deg", "estimator",
        "Compass heading error assumed by the non-holonomic constraint."))
    # sideways slip a skid-steer rover still has
    nhc_slip_sigma_mps: float = field(default=0.02, metadata=param(
        "EST_NHC_SLIP", REAL32, 0.0, 5.0, "m/s", "estimator", "Sideways slip the non-holonomic constraint allows."))
    use_nhc: bool = field(default=True, metadata=param(
        "EST_NHC_ENABLE", INT8, 0, 1, "", "estimator",
        "Use the non-holonomic constraint (a skid-steer rover moves along its heading).",
        values="0:Disabled,1:Enabled", convert=FLAG))
    compass_bias_tau_s: float = field(default=30.0, metadata=param(
        "EST_HDG_BIAS_TAU", REAL32, 0.1, 3600.0, "s", "estimator",
        "Time constant of the compass bias learnt from the GPS course while driving straight."))
    compass_bias_min_speed_mps: float = field(default=0.4, metadata=param(
        "EST_HDG_MIN_SPD", REAL32, 0.0, 10.0, "m/s", "estimator", "Compass bias is learnt only above this speed."))
    compass_bias_max_yaw_rate_dps: float = field(default=4.0, metadata=param(
        "EST_HDG_MAX_YAW", REAL32, 0.0, 90.0, "deg/s", "estimator",
        "Compass bias is learnt only while turning slower than this."))
    # dead reckoning while the GPS is out: the speed the motors are commanded, along the compass heading
    dr_speed_sigma_mps: float = field(default=0.15, metadata=param(
        "EST_DR_SPD_SIG", REAL32, 0.0, 5.0, "m/s", "estimator",
        "While the GPS is lost or degraded, the velocity is measured as the commanded speed along the compass "
        "heading, with this error (0: no such measurement, the velocity stays the last one the GPS gave)."))
    # the rover stands while its motors are commanded still: its velocity is zero
    rest_speed_sigma_mps: float = field(default=0.05, metadata=param(
        "EST_REST_SIG", REAL32, 0.0, 5.0, "m/s", "estimator",
        "While the motors are commanded still in a driving mode (stopped on a waypoint, turning on the spot, "
        "waiting to start), the velocity is measured as what the rover still coasts at through the motors' lag "
        "(falling to zero) with this error, unless the receiver's Doppler speed says the rover moves faster (a "
        "push): the estimate stops when the rover does instead of coasting on at the velocity it had. 0: no "
        "such measurement."))


@dataclass(frozen=True, slots=True)
class Pose:
    t_s: float
    e_m: float
    n_m: float
    ve_mps: float
    vn_mps: float
    heading_deg: float
    pos_sigma_m: float
    valid: bool
    yaw_rate_dps: float | None = None
    """The gyro's turn rate (clockwise positive), when an IMU gives one; None with a compass alone."""

    @property
    def speed_mps(self) -> float:
        return math.hypot(self.ve_mps, self.vn_mps)


_H_E = [1.0, 0.0, 0.0, 0.0]
_H_N = [0.0, 1.0, 0.0, 0.0]
_H_VE = [0.0, 0.0, 1.0, 0.0]
_H_VN = [0.0, 0.0, 0.0, 1.0]


#: The least white position noise (m, per axis) of each receiver solution, by GGA quality: a fix is never
#: weighted as more precise than its solution can be. GPS_POS_SIGMA is tuned for the receiver's best
#: solution (0.015 m for an RTK fixed ZED-F9P); when the corrections stop, the receiver falls back to RTK
#: float and then to a standalone fix, and weighting those at 0.015 m made the gate reject nearly all (the
#: rover held, "GPS lost"). RTK float: about 0.3 m CEP; DGPS/SBAS and standalone: the NEO-6M's white part
#: (GPS_POS_SIGMA's default). RTK fixed (4) and unknown solutions keep GPS_POS_SIGMA.
SOLUTION_SIGMA_FLOOR_M: dict[int, float] = {1: 0.7, 2: 0.5, 5: 0.25}

#: GGA qualities by how good the solution is: a fix that moves up to RTK float or fixed resets the position.
_SOLUTION_RANK: dict[int, int] = {1: 0, 2: 1, 5: 2, 4: 3}
_RESET_RANK = 2  # RTK float and better


def position_sigma_m(gps_pos_sigma_m: float, quality: int | None) -> float:
    """The position noise to weight a fix of this solution (GGA quality) by: GPS_POS_SIGMA, or the
    solution's floor when that is larger."""
    return max(gps_pos_sigma_m, SOLUTION_SIGMA_FLOOR_M.get(quality, 0.0)) if quality is not None else gps_pos_sigma_m


def _update(kf: KalmanFilter, z: np.ndarray, r: np.ndarray, h: np.ndarray) -> None:
    """The filter's update with a measurement of any size (``dim_z`` follows the measurement)."""
    kf.dim_z = z.shape[0]
    kf.update(z, R=r, H=h)


class PoseEstimator:
    def __init__(self, frame: LocalFrame, config: EstimatorConfig | None = None) -> None:
        self.frame = frame
        self.config = config if config is not None else EstimatorConfig()
        self.glitches_rejected = 0
        self.reacquisitions = 0
        self.position_resets = 0
        self.fixes_used = 0
        self._solution_rank: int | None = None  # of the last valid fix's solution (``_SOLUTION_RANK``)
        self._reset_en = (0.0, 0.0)  # the position resets' sum since take_position_reset
        self._kf: KalmanFilter | None = None
        self._kf_t_s = 0.0
        self._rejected_since_s: float | None = None
        self._rejected_last_en: tuple[float, float] | None = None
        self._compass_heading_deg: float | None = None
        self._compass_t_s = 0.0
        self._yaw_rate_dps = 0.0
        self._gyro_rate_dps: float | None = None
        self._gyro_t_s = -math.inf
        self.compass_bias_deg = 0.0
        self._last_gps_t_s: float | None = None
        self._last_fix_speed_mps: float | None = None  # the last valid fix's Doppler speed
        self._heading_sum_sin = 0.0
        self._heading_sum_cos = 0.0
        self._heading_sum_n = 0
        # The last pose, while no input came since: the vehicle and its readers ask for the same instant
        # two or three times a cycle.
        self._pose_cache: Pose | None = None

    # ----- inputs -------------------------------------------------------------------------
    def on_gps(self, lat_deg: float | None, lon_deg: float | None, speed_mps: float | None,
               course_deg: float | None, valid: bool, now_s: float, quality: int | None = None) -> bool:
        """Feed one fix; returns True when it was used, False when absent, invalid or gated out.
        ``quality``: the receiver's solution (GGA quality); a worse one than GPS_POS_SIGMA was set for
        is weighted by its own noise (``position_sigma_m``)."""
        self._pose_cache = None
        if not valid or lat_deg is None or lon_deg is None:
            return False
        c = self.config
        pos_sigma_m = position_sigma_m(c.gps_pos_sigma_m, quality)
        e_m, n_m = self.frame.to_en(lat_deg, lon_deg)
        self._last_fix_speed_mps = speed_mps
        vel = None
        if speed_mps is not None and course_deg is not None:
            course = math.radians(course_deg)
            vel = (speed_mps * math.sin(course), speed_mps * math.cos(course))
        self._learn_compass_bias(speed_mps, course_deg)
        rank = _SOLUTION_RANK.get(quality) if quality is not None else None
        upgraded = rank is not None and rank >= _RESET_RANK and self._solution_rank is not None \
            and rank > self._solution_rank
        if rank is not None:
            self._solution_rank = rank
        if self._kf is None:
            self._init_filter(e_m, n_m, vel, now_s)
            return True
        self._predict_to(now_s)
        kf = self._kf
        x = kf.x
        # The fix describes where the rover was latency_s ago: carry it forward to now.
        e_m += float(x[2, 0]) * c.latency_s
        n_m += float(x[3, 0]) * c.latency_s
        ye = e_m - float(x[0, 0])
        yn = n_m - float(x[1, 0])
        if upgraded:
            self._reset_position(e_m, n_m, pos_sigma_m)
            self._rejected_since_s = None
            self._rejected_last_en = None
            self.fixes_used += 1
            self._last_gps_t_s = now_s
            return True
        p = kf.P
        r_pos = pos_sigma_m**2
        s_ee = p[0, 0] + r_pos
        s_nn = p[1, 1] + r_pos
        s_en = p[0, 1]
        det = s_ee * s_nn - s_en * s_en
        d2 = (ye * ye * s_nn - 2.0 * ye * yn * s_en + yn * yn * s_ee) / det
        if d2 > c.gate_chi2:
            return self._on_gated(e_m, n_m, vel, now_s)
        self._rejected_since_s = None
        self._rejected_last_en = None
        z = [e_m, n_m]
        rows = [_H_E, _H_N]
        variances = [r_pos] * 2
        if vel is not None:
            z += [vel[0], vel[1]]
            rows += [_H_VE, _H_VN]
            variances += [c.gps_vel_sigma_mps**2] * 2
        if c.use_nhc and self._heading_sum_n:
            row, variance = self._nhc_row()
            z.append(0.0)
            rows.append(row)
            variances.append(variance)
        _update(kf, np.array(z).reshape(-1, 1), np.diag(variances), np.array(rows))
        self.fixes_used += 1
        self._last_gps_t_s = now_s
        return True

    def _nhc_row(self) -> tuple[list[float], float]:
        """Non-holonomic constraint: a wheeled rover does not move sideways, so the velocity
        component across the compass heading (averaged since the last fix) is measured as zero.
        It carries the compass's precise direction into the velocity, which GPS Doppler alone
        knows only to 0.1 m/s per axis. Returns the measurement row and its variance."""
        kf = self._kf
        assert kf is not None
        c = self.config
        psi = math.atan2(self._heading_sum_sin, self._heading_sum_cos) - math.radians(self.compass_bias_deg)
        self._heading_sum_sin = self._heading_sum_cos = 0.0
        self._heading_sum_n = 0
        speed = math.hypot(float(kf.x[2, 0]), float(kf.x[3, 0]))
        sigma = math.hypot(speed * math.radians(c.nhc_heading_sigma_deg), c.nhc_slip_sigma_mps)
        return [0.0, 0.0, -math.cos(psi), math.sin(psi)], sigma * sigma

    def on_dead_reckoning(self, speed_mps: float, now_s: float) -> bool:
        """While the GPS is out: the rover moves at ``speed_mps`` (what its motors are commanded) along its
        compass heading. Without it the filter goes on at the velocity of the last fix, straight through a
        turn or a stop it does not see. Returns whether it was used (a filter, a heading, a sigma)."""
        return self._measure_speed_along_heading(speed_mps, self.config.dr_speed_sigma_mps, now_s)

    def on_motors_stopped(self, coast_speed_mps: float, now_s: float) -> bool:
        """The motors are commanded still (stopped, or turning on the spot): the rover's velocity is measured
        as what it still coasts at, ``coast_speed_mps`` along its heading (the command through the motors'
        lag, falling to zero), as PX4's EKF2 fuses a zero velocity when the vehicle is at rest; unless the
        last fix's Doppler speed says it moves faster than that (a push). Returns whether it was used."""
        gps_speed = self._last_fix_speed_mps
        if gps_speed is not None and gps_speed > abs(coast_speed_mps) + PUSHED_SPEED_MPS:
            return False
        return self._measure_speed_along_heading(coast_speed_mps, self.config.rest_speed_sigma_mps, now_s)

    def _measure_speed_along_heading(self, speed_mps: float, sigma_mps: float, now_s: float) -> bool:
        """The velocity measured as ``speed_mps`` along the compass heading, ``sigma_mps`` per axis (0: not
        measured). Returns whether it was (a filter, a heading, a sigma)."""
        self._pose_cache = None
        heading = self.heading_deg
        if self._kf is None or heading is None or sigma_mps <= 0.0:
            return False
        self._predict_to(now_s)
        rad = math.radians(heading)
        z = np.array([[speed_mps * math.sin(rad)], [speed_mps * math.cos(rad)]])
        _update(self._kf, z, np.diag([sigma_mps**2] * 2), np.array([_H_VE, _H_VN]))
        return True

    def on_yaw_rate(self, yaw_rate_dps: float, now_s: float) -> None:
        """The gyro's turn rate about the vertical (clockwise positive), from the AHRS."""
        self._pose_cache = None
        self._gyro_rate_dps = yaw_rate_dps
        self._gyro_t_s = now_s
        self._yaw_rate_dps = yaw_rate_dps

    def _gyro_rate(self, now_s: float) -> float | None:
        fresh = self._gyro_rate_dps is not None and now_s - self._gyro_t_s <= GYRO_RATE_FRESH_S
        return self._gyro_rate_dps if fresh else None

    def on_compass(self, heading_deg: float, now_s: float) -> None:
        self._pose_cache = None
        if self._compass_heading_deg is not None and self._gyro_rate(now_s) is None:
            dt = now_s - self._compass_t_s
            if dt > 0.0:
                rate = wrap_180_deg(heading_deg - self._compass_heading_deg) / dt
                # One-second low-pass: the rate only decides whether the rover is turning.
                alpha = min(1.0, dt / 1.0)
                self._yaw_rate_dps += alpha * (rate - self._yaw_rate_dps)
        self._compass_heading_deg = heading_deg
        self._compass_t_s = now_s
        rad = math.radians(heading_deg)
        self._heading_sum_sin += math.sin(rad)
        self._heading_sum_cos += math.cos(rad)
        self._heading_sum_n += 1

    # ----- output -------------------------------------------------------------------------
    @property
    def has_position(self) -> bool:
        return self._kf is not None

    @property
    def heading_deg(self) -> float | None:
        if self._compass_heading_deg is None:
            return None
        return wrap_360_deg(self._compass_heading_deg - self.compass_bias_deg)

    def pose(self, now_s: float) -> Pose:
        cached = self._pose_cache
        if cached is not None and cached.t_s == now_s:
            return cached
        self._pose_cache = pose = self._pose_at(now_s)
        return pose

    def _pose_at(self, now_s: float) -> Pose:
        heading = self.heading_deg
        rate = self._gyro_rate(now_s)
        if heading is not None and rate is not None:
            # The reading is carried to now along the gyro (at most GYRO_RATE_FRESH_S of it).
            heading = wrap_360_deg(heading + rate * max(0.0, min(now_s - self._compass_t_s, GYRO_RATE_FRESH_S)))
        if self._kf is None:
            return Pose(now_s, 0.0, 0.0, 0.0, 0.0, heading if heading is not None else 0.0, math.inf, False, rate)
        # As Python floats in one call each (numpy's element access is the slow part of a pose);
        # float64 and float arithmetic give the same bits.
        e, n, ve, vn = self._kf.x[:, 0].tolist()
        dt = now_s - self._kf_t_s
        p00, p11, p22, p33 = self._kf.P.diagonal().tolist()
        sigma = math.sqrt(max(0.0, p00 + p11 + (p22 + p33) * dt * dt))
        return Pose(now_s, e + ve * dt, n + vn * dt, ve, vn,
                    heading if heading is not None else 0.0, sigma, heading is not None, rate)

    def take_position_reset(self) -> tuple[float, float] | None:
        """The moves (east, north, m) of the estimate by position resets since last asked; None: none."""
        de_m, dn_m = self._reset_en
        if de_m == 0.0 and dn_m == 0.0:
            return None
        self._reset_en = (0.0, 0.0)
        return de_m, dn_m

    # ----- internals ----------------------------------------------------------------------
    def _reset_position(self, e_m: float, n_m: float, pos_sigma_m: float) -> None:
        """The position is (e, n) from now, as sure as the fix (velocity kept); the move is counted."""
        kf = self._kf
        assert kf is not None
        de_m, dn_m = e_m - float(kf.x[0, 0]), n_m - float(kf.x[1, 0])
        kf.x[0, 0], kf.x[1, 0] = e_m, n_m
        kf.P[0:2, :] = 0.0
        kf.P[:, 0:2] = 0.0
        kf.P[0, 0] = kf.P[1, 1] = pos_sigma_m**2
        self._reset_en = (self._reset_en[0] + de_m, self._reset_en[1] + dn_m)
        self.position_resets += 1

    def _init_filter(self, e_m: float, n_m: float, vel: tuple[float, float] | None, now_s: float) -> None:
        c = self.config
        kf = KalmanFilter(dim_x=4, dim_z=4)
        ve, vn = vel if vel is not None else (0.0, 0.0)
        kf.x = np.array([[e_m], [n_m], [ve], [vn]])
        vel_var = c.gps_vel_sigma_mps**2 if vel is not None else 1.0
        kf.P = np.diag([c.gps_pos_sigma_m**2] * 2 + [vel_var] * 2)
        kf.H = np.eye(4)
        kf.R = np.diag([c.gps_pos_sigma_m**2] * 2 + [c.gps_vel_sigma_mps**2] * 2)
        self._kf = kf
        self._kf_t_s = now_s
        self._last_gps_t_s = now_s
        self.fixes_used += 1

    def _predict_to(self, now_s: float) -> None:
        kf = self._kf
        assert kf is not None
        dt = now_s - self._kf_t_s
        if dt <= 0.0:
            return
        c = self.config
        f = np.array([[1.0, 0, dt, 0], [0, 1.0, 0, dt], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])
        qa = c.accel_psd_m2_per_s3
        qp = c.pos_drift_psd_m2_per_s * dt + qa * dt**3 / 3.0
        qpv = qa * dt**2 / 2.0
        qv = qa * dt
        q = np.array([[qp, 0, qpv, 0], [0, qp, 0, qpv], [qpv, 0, qv, 0], [0, qpv, 0, qv]])
        kf.predict(F=f, Q=q)
        self._kf_t_s = now_s

    def _on_gated(self, e_m: float, n_m: float, vel: tuple[float, float] | None, now_s: float) -> bool:
        c = self.config
        self.glitches_rejected += 1
        last = self._rejected_last_en
        agrees = last is not None and math.hypot(e_m - last[0], n_m - last[1]) < c.reacquire_agree_m
        if self._rejected_since_s is None or not agrees:
            self._rejected_since_s = now_s
        self._rejected_last_en = (e_m, n_m)
        if now_s - self._rejected_since_s >= c.reacquire_after_s:
            # Consistent fixes far from our belief for this long: the receiver re-acquired.
            self._init_filter(e_m, n_m, vel, now_s)
            self.reacquisitions += 1
            self._rejected_since_s = None
            self._rejected_last_en = None
            return True
        return False

    def _learn_compass_bias(self, speed_mps: float | None, course_deg: float | None) -> None:
        c = self.config
        if (
            self._compass_heading_deg is None
            or speed_mps is None
            or course_deg is None
            or speed_mps < c.compass_bias_min_speed_mps
            or abs(self._yaw_rate_dps) > c.compass_bias_max_yaw_rate_dps
        ):
            return
        dt = 0.2 if self._last_gps_t_s is None else max(0.0, self._compass_t_s - self._last_gps_t_s)
        alpha = min(1.0, max(dt, 0.05) / c.compass_bias_tau_s)
        observed_bias = wrap_180_deg(self._compass_heading_deg - course_deg)
        self.compass_bias_deg = wrap_180_deg(
            self.compass_bias_deg + alpha * wrap_180_deg(observed_bias - self.compass_bias_deg)
        )
