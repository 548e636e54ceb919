"""Tightly coupled range EKF: one update per range as it arrives, a bias state per beacon, a self-tuning mixture.

State (x, y, yaw, beta_1 .. beta_m) in the map frame; beta_j is beacon j's slowly varying range bias (a random
walk: the time-correlated part of the error, NLOS through the same wall, antenna delay), added when the beacon
is first heard. Prediction is libRSF's odometry model (displacement in the frame of the earlier pose) with the
odometry's own covariance. A range r to beacon b updates with h = |p - b| + beta_j + e_b(p) + delta_j: e_b the
per-beacon correction of a range-error map (if given) and delta_j its residual, a state of its own (below), and the
error e modelled by a
`SelfTuningMixture` re-estimated online: each range is weighted by its responsibilities (IRLS), so an NLOS range
counts little instead of being dropped with its whole fix.

The map's residual delta_j is not white: the map is wrong by the same amount wherever its data are the same (a
standing robot hears the same error for minutes, a smoothed NLOS edge is wrong along the whole edge). Added to R,
its variance was fused anew with every range, and the filter grew confident in the map's error (thesis-maze
seed 1: NEES 11, assisted 2x worse than unassisted). So delta_j is an Ornstein-Uhlenbeck process along the path
travelled, with the map's variance v(p) as its marginal variance and correlation exp(-s / L) over a distance s:
between two ranges of beacon j, delta_j <- a delta_j + w, a = rho min(1, sqrt(v_new / v_old)),
var w = v_new - a^2 v_old (the variance the map adds away from its data is new, independent error; what it loses
near data is forgotten).

Heading is not observable from the first ranges, so `RangeLocalizer` starts a bank of EKFs, one per heading
hypothesis, all at the position multilaterated from the first ranges (motion compensated by each hypothesis'
own odometry), and drops hypotheses whose range likelihood falls behind. Everything takes time as an argument.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from assistloc_host.ranging.contact import Contact, front_contact
from assistloc_host.ranging.mixture import SelfTuningMixture


HEADING_BIAS = "heading"  # the slot of the heading-bias state (beacon slots are beacon names)
MAP_RESIDUAL = "map:"  # prefix of the slot of a beacon's map-residual state
MAP_OFFSET = ("map offset:x", "map offset:y")  # the slots of the map's reference offset (map_offset_sigma)
# slots of the odometry's systematic errors: distance scale, turn scale, curvature (rad per metre driven)
ODOMETRY_ERRORS = ("odometry:scale", "odometry:turn", "odometry:curvature")
# Measured spread of a differential drive's systematic wheel errors (docs/scenarios.md, "wheel systematic": the
# OptiOdom robot, 22 sets under motion capture): each wheel's effective radius within +-1.1 %, the effective
# wheelbase within +-1.5 %, both uniform over that half range
WHEEL_RADIUS_SPREAD = 0.011
WHEEL_BASE_SPREAD = 0.015
# Turning in place scrubs the tyres' contact patches: the effective wheelbase grows by half the contact width times
# the share of spin |v_r - v_l| / (|v_r| + |v_l|) (docs/scenarios.md, "turning scrub": +1.0..+2.4 %, middle +1.7 %,
# of the OptiOdom robot's base in its turns in place, i.e. a 7 mm contact width at our 0.21 m base). The measured
# range, 2 b (1.0..2.4 %) = 4.2..10.1 mm, is the prior's: uniform, half range 2.9 mm. The filter estimates the
# robot's own scrub from there (a state), so a robot with other tyres is not held to that one's.
TYRE_CONTACT_WIDTH = 0.007
TYRE_CONTACT_SPREAD = 0.0029
SCRUB = "odometry:scrub"
# A contact (`RangeLocalizer.contact`) is refused when an obstacle on the other side is at least this likely relative
# to the nearest: one in twenty, the 2-sigma rule's odds (a 5 % tail)
CONTACT_AMBIGUITY = 0.05
MAP_GRADIENTS = ("off", "jacobian", "input")  # RangeFilterConfig.map_gradient
MAP_SPREADS = ("cells", "sigma", "detour")  # RangeFilterConfig.map_spread


def turn_scrub(wheel_base: float, contact_width: float = TYRE_CONTACT_WIDTH,
               spread: float = TYRE_CONTACT_SPREAD) -> tuple[float, float]:
    """RangeFilterConfig.turn_scrub: prior mean and sigma of a turn in place's wheelbase growth over the base (half
    the contact width over the base; the width uniform in +-spread)."""
    return 0.5 * contact_width / wheel_base, 0.5 * spread / math.sqrt(3.0) / wheel_base


def odometry_error_sigmas(wheel_base: float, radius_spread: float = WHEEL_RADIUS_SPREAD,
                          base_spread: float = WHEEL_BASE_SPREAD) -> tuple[float, float, float]:
    """Prior sigmas of the odometry's systematic errors (RangeFilterConfig.odometry_error_sigmas) from wheel errors
    uniform in +-radius_spread (each wheel) and +-base_spread. With e_l, e_r the radius errors and e_b the base's,
    v = v_m (1 + (e_l + e_r) / 2) and w = w_m (1 + (e_l + e_r) / 2 - e_b) + v_m (e_r - e_l) / b to first order:
    a distance scale, a turn scale and a curvature that turns the robot while it drives straight."""
    u_r, u_b = radius_spread ** 2 / 3.0, base_spread ** 2 / 3.0  # variance of U(-a, a): a^2 / 3
    return (math.sqrt(u_r / 2.0), math.sqrt(u_r / 2.0 + u_b), math.sqrt(2.0 * u_r) / wheel_base)


@dataclass(frozen=True)
class RangeFilterConfig:
    stated_sigma: float = 0.1  # m: the range noise the log/receiver states (scales the mixture's start)
    bias_prior_sigmas: float = 1.0  # initial bias sigma, in stated sigmas: a bias of the order of the noise
    bias_drift_time: float = 300.0  # s: the bias may drift one stated sigma in this time (random walk)
    headings: int = 12  # heading hypotheses at start
    prune_nats: float = 12.0  # a hypothesis this far behind the best in log-likelihood is dropped
    init_window: float = 2.0  # s: ranges this close in time may form the first fix
    min_beacons: int = 3
    mixture_memory: float = 2000.0  # ranges
    # A magnetometer heading carries a slowly varying error (the building's field, the motors' field): a bias
    # state of its own, a random walk of this rate, so its error is not fused as white noise (10 deg from a steel
    # rack or a rebar floor is common indoors; it changes over metres, i.e. seconds at robot speed)
    heading_bias_sigma: float = 0.2  # rad
    heading_bias_rate: float = 0.02 ** 2  # rad^2/s
    # The headings' reference is the start pose: the magnetometer's calibration spin turns in place on the start spot
    # and takes the start yaw as its reference, and the magnetic map's heading is referred to the field there
    # (RangeEstimator.heading_reference). On that spot a heading's bias is the start yaw's own error, not a free
    # heading_bias_sigma: without that the first headings after the spin are read as a compass bias and the yaw
    # keeps the spin's odometry error (thesis-maze seed 2 `client`, true heading: 4.4 deg off after a 16 s, 8.2 rad
    # spin, 0.05 m off in y 5 s later). With this, `start_at` adds the heading-bias state with the bias's error the
    # negative of the yaw's (variance the start yaw's), still until the first heading (the spin stands on the
    # reference spot), then walking at heading_bias_rate. Measured mixed (docs/localization.md), off
    heading_bias_from_start: bool = False
    # A heading from the magnetic map is referred to the mapped field at the calibration spot (RangeEstimator's
    # reference bracket), so its constant bias is the map's error there (measured: 0.4-13 deg, the client's own
    # calibration 0.2 deg at most), whose variance the map states there (`heading(bias_var=)`). With this, the
    # heading-bias state of such a heading starts from that variance instead of heading_bias_sigma, and walks at
    # heading_bias_rate as before: held constant it was worse on 8-10 of 14 replayed clients (the map's error along
    # a route off the lead's path is slower than its OU state; docs/localization.md). Measured mixed, off
    heading_bias_from_map: bool = False
    # A magnetic map heading looked up at the filter's position: the position's uncertainty through the map's slope,
    # g^T P g with g the gradient of the mapped field's angle (`MagneticMap.angle_gradient`), added to the heading's
    # white variance, as the range map's "input" rule (map_gradient) does for a range. Off
    heading_map_spread: bool = False
    # A mapped heading's white (sensor) variance times this. The agent states the calibration's scatter, taken in a
    # steady spin where the motors' currents are constant; driving, the currents swing with every weave and so does
    # the motors' field at the sensor. Measured on warehouse-long's lower aisle (docs/localization.md, issue 12zh):
    # the heading's error less its 5 s median is 1.14-1.41 deg rms against 0.55-0.66 deg stated, a variance 3.6-5.3
    # times the stated one, and not white (it oscillates at about 2 Hz). 1: the stated variance (off)
    heading_sensor_scale: float = 1.0
    # Prior sigmas of the odometry's systematic errors (distance scale, turn scale, curvature in rad/m), constant
    # states of the filter (`odometry_error_sigmas(wheel_base)`: wheel radii and base as measured); 0: not
    # modelled. The odometry's own covariance is white: a wheel 1 % large makes every metre 1 cm long, an error
    # that grows with the distance, not with its square root.
    odometry_error_sigmas: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # With the odometry's systematic errors: the effective wheelbase's growth in a turn in place, as a share of the
    # base, prior mean and sigma (`turn_scrub(wheel_base)`), a constant state; the turn rate is w (1 - scrub spin),
    # spin = |w| b / max(2 |v|, |w| b). Without it a turn in place and a drive straight share one turn scale, which
    # takes their mixture and is sure of it (replayed: thesis-maze seed 3 `client` 0.027 against a wheel error of
    # 0.0125); sigma 0: not modelled
    turn_scrub: tuple[float, float] = (0.0, 0.0)
    wheel_base: float = 0.0  # m: the nominal base, for the spin share of turn_scrub
    # How a map's correction e_b(p) enters the range model h(p) = |p - b| + beta + e_b(p) + delta, given its gradient
    # g = grad e_b at the predicted position (`range(correction_grad=)`): "off", e_b a constant looked up there (H_p
    # = u); "jacobian", the model linearised with it (H_p = u + g: the EKF's own linearisation, so the spread of e_b
    # over the position's uncertainty, g^T P g, is in the innovation's variance and the range observes the position
    # through the map's slope too); "input", e_b's uncertain-input variance g^T P_p g added to R with H_p = u (the
    # first-order uncertain-input GP prediction: the map's slope only widens the range, never informs the position)
    map_gradient: str = "off"
    # where the map's slope and spread come from: "cells", central differences over the lookup cells at the predicted
    # position; "sigma", statistical linear regression of the map over the position's covariance (sigma points:
    # the mean over the covariance, its slope, and the residual variance added to R); "detour", the slope of the
    # map's physical mean alone (the detour over or around the lidar map's obstacles, `RangeErrorMap.detour_gradient`),
    # its GP residual and trend held constant: the obstacles' geometry is what the lead's lidar measured, the
    # residual's shape is fitted to sparse cells (docs/localization.md, issue 12zg)
    map_spread: str = "cells"
    # The map's reference offset: a lead whose reference was off by d where it mapped stores e - u.d, so every
    # beacon's correction there is wrong as if the client stood at p + d: one error shared by all beacons, which
    # the per-beacon residuals (independent) average away. A 2-D state, an Ornstein-Uhlenbeck process along the
    # path like the residuals: marginal sigmas along the map's x and y (m; the lead's reference error, a constant:
    # measured mixed, off; `map_offset_from_map` takes them from the map) and the distance (m) over which it
    # decorrelates (the lead's reference error falls to 1/e over 3.5-5.75 m of its path, median 4.9, thesis-maze
    # and warehouse-long seeds 1-2, docs/localization.md); sigmas 0: off
    map_offset_sigma: tuple[float, float] = (0.0, 0.0)
    map_offset_length: float = 5.0
    # The offset's marginal variances from the map instead: the reference covariance its cells carry where the
    # range is corrected (`CellGPMap.reference_cov`, the lead's stated covariance with its SLAM's drift; its xx and
    # yy, given with each range, `range(offset_var=)`), varying along the path as a map residual's does; the
    # constant sigmas are then unused. Measured mixed (docs/localization.md), off
    map_offset_from_map: bool = False
    # The map refused where it disagrees with the unassisted twin (the same filter without maps, run beside it:
    # `agent.estimators.RangeEstimator.twin`): while the squared Mahalanobis distance of the two positions under the
    # sum of their covariances, averaged over `twin_gate_time` s, exceeds `twin_gate`, ranges go in uncorrected. A map
    # wrong but sure (the lead's reference off beyond what it states) pulls the assisted estimate where no range
    # can show it. Measured mixed (docs/localization.md, "thesis-maze seeds 3-5"); 0: off
    twin_gate: float = 0.0
    twin_gate_time: float = 10.0
    # A range or heading later than the last odometry is held until the odometry covering its time has come, then
    # predicted to with that interval's velocity (the odometry gives the mean velocity over the interval ending at
    # its time, known only at that end). Without it a measurement inside an interval is predicted to with the
    # previous interval's velocity, and the next odometry covers only the rest of the interval with its own: while
    # the velocity changes (rocking at +-2 rad/s, reversing every 0.15 s) the filters turned +10.95 deg where the
    # odometry turned +6.75 (docs/localization.md, issues 12zj, 12zk). Held measurements lag the pose by at most
    # one odometry period. Measured mixed end to end, off
    hold_for_odometry: bool = False

    def __post_init__(self) -> None:
        if self.map_gradient not in MAP_GRADIENTS:
            raise ValueError(f"map_gradient must be one of {MAP_GRADIENTS}, got {self.map_gradient!r}")
        if self.map_spread not in MAP_SPREADS:
            raise ValueError(f"map_spread must be one of {MAP_SPREADS}, got {self.map_spread!r}")
        if not (self.heading_sensor_scale > 0.0 and math.isfinite(self.heading_sensor_scale)):
            raise ValueError(f"heading_sensor_scale must be a finite number > 0, got {self.heading_sensor_scale!r}")
        if not (self.twin_gate >= 0.0 and self.twin_gate_time > 0.0):
            raise ValueError(f"twin_gate must be >= 0 and twin_gate_time > 0, got {self.twin_gate!r}, "
                             f"{self.twin_gate_time!r}")
        sx_sy = self.map_offset_sigma
        if not (len(sx_sy) == 2 and min(sx_sy) >= 0.0 and self.map_offset_length > 0.0):
            raise ValueError(f"map_offset_sigma must be >= 0 and map_offset_length > 0, got {self.map_offset_sigma!r}"
                             f" and {self.map_offset_length!r}")


@dataclass(frozen=True)
class ContactUpdate:
    """What `RangeLocalizer.contact` did to its best hypothesis: the contact it took, the variance scale it applied
    first (1: none), and the pose (x, y, yaw) before and after."""

    contact: Contact
    scale: float
    before: tuple[float, float, float]
    after: tuple[float, float, float]
    ambiguous: bool = False  # refused: an obstacle on the other side was nearly as likely (nothing changed)


class _Hypothesis:
    """One EKF of the bank."""

    __slots__ = ("x", "P", "slot", "mixture", "loglik", "t", "q", "map_at", "odo", "scrub", "offset_at",
                 "heading_held")

    def __init__(self, pose: np.ndarray, pose_cov: np.ndarray, t: float, mixture: SelfTuningMixture):
        self.x = np.array(pose, float)
        self.P = np.array(pose_cov, float)
        self.slot: dict[str, int] = {}
        self.mixture = mixture
        self.loglik = 0.0
        self.t = t
        self.q = np.zeros(len(self.x))  # random-walk rate of every state (the bias states'), per second
        self.map_at: dict[str, tuple[float, float, float]] = {}  # map-residual slot -> (x, y, v) of its last update
        self.odo: tuple[int, int, int] | None = None  # slots of the odometry's systematic errors, if modelled
        self.scrub: int | None = None  # slot of the turning scrub, if modelled
        # where the map offset state was last carried to, and its marginal variances (x, y) there
        self.offset_at: tuple[float, float, float, float] | None = None
        self.heading_held = False  # the heading-bias state held on the start spot until the first heading


class RangeLocalizer:
    """Online client estimator. Feed `odometry(t, vel, var)` (velocity held over the interval ending at t) and
    `range(t, beacon, bx, by, r, var)` in time order; `pose()` gives the best hypothesis' (x, y, yaw) and 3x3
    covariance, `None` before the first fix. With `RangeFilterConfig.hold_for_odometry`, ranges and headings after
    the last odometry wait for the next one (`held`) and `pose()` does not hold them yet."""

    def __init__(self, config: RangeFilterConfig = RangeFilterConfig()):
        self.config = config
        self.bank: list[_Hypothesis] = []
        self._pending: list[tuple] = []  # events before the first fix
        self._vel = np.zeros(3)
        self._vel_var = np.full(3, 1.0)
        self._t_odom: float | None = None
        self.ranges_used = 0
        # hold_for_odometry: (t, "range" | "heading", arguments) of the measurements after the last odometry
        self.held: list[tuple] = []

    # --- inputs -------------------------------------------------------------------------------------
    def odometry(self, t: float, vel, var) -> None:
        vel = np.asarray(vel, float)
        var = np.asarray(var, float)
        if not self.bank:
            self._start_before(t)
        if not self.bank:
            self._pending.append(("odom", t, vel, var))
            self._vel, self._vel_var, self._t_odom = vel, var, t
            return
        if self.held:
            self._release(t, vel, var)
        for h in self.bank:
            self._predict(h, t, vel, var)
        self._vel, self._vel_var, self._t_odom = vel, var, t

    def _holds(self, t: float) -> bool:
        """Whether a measurement at t waits for the odometry covering it (hold_for_odometry): it is later than the
        last odometry, so the velocity up to it is not known yet."""
        return self.config.hold_for_odometry and self._t_odom is not None and t > self._t_odom

    def _release(self, t: float | None, vel: np.ndarray, var: np.ndarray) -> None:
        """Apply the held measurements up to t (None: all) in time order, each predicted to with vel."""
        self.held.sort(key=lambda e: e[0])  # stable: equal stamps keep their arrival order
        n = len(self.held) if t is None else sum(1 for e in self.held if e[0] <= t)
        due, self.held = self.held[:n], self.held[n:]
        for te, kind, args in due:
            if kind == "range":
                self._range(te, vel, var, *args)
            else:
                self._heading(te, vel, var, *args)

    def range(self, t: float, beacon: str, bx: float, by: float, r: float, var: float,
              correction: float = 0.0, correction_var: float = 0.0, dz: float = 0.0,
              correction_length: float = math.inf, correction_grad: tuple[float, float] = (0.0, 0.0),
              correction_spread: float = 0.0, offset_var: tuple[float, float] = (0.0, 0.0)) -> None:
        """One range r (3-D: dz is the beacon's height above the receiver) with its noise variance; a map's
        correction with its variance, the distance over which its error decorrelates (correction_var 0: no map),
        its gradient in the position (used as `RangeFilterConfig.map_gradient` says), the variance of it a linear
        model leaves over the position's uncertainty (white, added to R) and the variances (x, y) of the reference
        the map was measured against there (the offset state's, with `RangeFilterConfig.map_offset_from_map`)."""
        if not self.bank:
            self._start_before(t)
        if not self.bank:
            self._pending.append(("range", t, beacon, bx, by, r, var, correction, correction_var, dz,
                                  correction_length, correction_grad, correction_spread, offset_var))
            return
        args = (beacon, bx, by, r, var, correction, correction_var, dz, correction_length, correction_grad,
                correction_spread, offset_var)
        if self._holds(t):
            self.held.append((t, "range", args))
            return
        self._range(t, self._vel, self._vel_var, *args)

    def _range(self, t: float, vel: np.ndarray, vel_var: np.ndarray, *args) -> None:
        """`range`'s update of every hypothesis, predicted to t with vel."""
        for h in self.bank:
            if t > h.t:
                self._predict(h, t, vel, vel_var)
            self._update(h, *args)
        self.ranges_used += 1
        self._prune()

    def heading(self, t: float, yaw: float, var: float, gate: float = 5.0, correction_var: float = 0.0,
                correction_length: float = math.inf, bias_var: float | None = None) -> bool | None:
        """A heading measurement (a calibrated magnetometer), a plain Kalman update on the yaw; refused (False)
        beyond `gate` sigmas, as a disturbed field is no heading. Ignored before the first fix. A heading from a
        map (the magnetic map) carries the map's error as a state of its own (correction_var, decorrelating over
        correction_length of path, as a range map's residual), not as white noise in var; bias_var: the variance
        of its reference's error, the heading-bias state's prior (`RangeFilterConfig.heading_bias_from_map`).
        None: held for the next odometry (`RangeFilterConfig.hold_for_odometry`), whether it is used is decided then."""
        if not self.bank:
            return False
        args = (yaw, var, gate, correction_var, correction_length, bias_var)
        if self._holds(t):
            self.held.append((t, "heading", args))
            return None
        return self._heading(t, self._vel, self._vel_var, *args)

    def _heading(self, t: float, vel: np.ndarray, vel_var: np.ndarray, yaw: float, var: float, gate: float,
                 correction_var: float, correction_length: float, bias_var: float | None) -> bool:
        """`heading`'s update of every hypothesis, predicted to t with vel."""
        used = False
        cfg = self.config
        from_map = cfg.heading_bias_from_map and bias_var is not None
        for h in self.bank:
            if t > h.t:
                self._predict(h, t, vel, vel_var)
            j = h.slot.get(HEADING_BIAS)
            if j is None:
                j = self._add_bias(h, HEADING_BIAS, math.sqrt(bias_var) if from_map else cfg.heading_bias_sigma,
                                   cfg.heading_bias_rate)
            elif h.heading_held:  # held on the reference spot since start_at (heading_bias_from_start): walks from now
                h.heading_held = False
                h.q[j] = cfg.heading_bias_rate
                if from_map:  # the start yaw's part was added there, the reference's comes now
                    h.P[j, j] += bias_var
            m = (self._map_residual(h, HEADING_BIAS, correction_var, correction_length) if correction_var > 0.0
                 else None)
            d = yaw - h.x[2] - h.x[j]
            if m is not None:
                d -= h.x[m]
            nu = math.atan2(math.sin(d), math.cos(d))
            ph = h.P[:, 2] + h.P[:, j]  # P H^T, H = (0, 0, 1, .., 1 at j, 1 at m)
            if m is not None:
                ph = ph + h.P[:, m]
            s = ph[2] + ph[j] + (ph[m] if m is not None else 0.0) + var
            if nu * nu > gate * gate * s:
                continue
            k = ph / s
            h.x += k * nu
            h.P -= np.outer(k, ph)
            h.P = 0.5 * (h.P + h.P.T)
            used = True
        return used

    def heading_reference_moved(self, var: float) -> None:
        """The mapped headings' reference was looked up again (a new map version): its error may have changed, by
        up to the new variance var; with `heading_bias_from_map` the heading-bias state is widened by it."""
        if not self.config.heading_bias_from_map:
            return
        for h in self.bank:
            j = h.slot.get(HEADING_BIAS)
            if j is not None and not h.heading_held:
                h.P[j, j] += var

    def contact(self, t: float, points: np.ndarray, standoff: float, sigma: float, reach: float,
                inflate_sigmas: float = 2.0, reanchor_heading: bool = False) -> ContactUpdate | None:
        """A stall against an obstacle while driving forward: each hypothesis takes the nearest of the obstacle
        `points` (n x 2) in front of it (`contact.front_contact`) as touched, its centre `standoff` (m) from it with
        noise sigma (m). The stall proves the filter too sure: first the position along the contact's normal and the
        range-error states (beacon biases, map residuals and offset) are stretched by one factor, their
        correlations kept (the position across the normal is not), so that the offset along the normal is within
        `inflate_sigmas` of the position's sigma along it; then an EKF
        update of the distance (Joseph form, no gate: the contact happened). Hypotheses with no point within
        `reach` are left unchanged, and so are those for which an obstacle on the other side (`Contact.rival`) is
        at least CONTACT_AMBIGUITY times as likely under that inflated prior (along an aisle both shelves are in
        front). With reanchor_heading, a hypothesis that took the contact then re-anchors its heading-bias state
        (`_reanchor_heading`). Returns the best hypothesis' update, None if it had no point in reach."""
        if not self.bank:
            return None
        if self.held:  # a stall is now: what waits goes in first, with the last velocity (the robot has stopped)
            self._release(None, self._vel, self._vel_var)
        out = None
        best = max(self.bank, key=lambda b: b.loglik)
        for h in self.bank:
            if t > h.t:
                self._predict(h, t, self._vel, self._vel_var)
            before = (float(h.x[0]), float(h.x[1]), float(h.x[2]))
            c = front_contact(points, before[0], before[1], before[2], math.sqrt(max(h.P[2, 2], 0.0)), standoff,
                              reach)
            if c is None:
                continue
            ambiguous = _ambiguous(c, h.P, inflate_sigmas)
            scale = 1.0 if ambiguous else self._contact_update(h, c, sigma, inflate_sigmas)
            if reanchor_heading and not ambiguous:
                self._reanchor_heading(h)
            if h is best:
                out = ContactUpdate(c, scale, before, (float(h.x[0]), float(h.x[1]), float(h.x[2])), ambiguous)
        return out

    def _contact_update(self, h: _Hypothesis, c: Contact, sigma: float, inflate_sigmas: float) -> float:
        """Inflate, then update h with the contact c: h(p) = |p - c| = standoff, H = n on the position. Returns the
        variance scale applied (1: none needed)."""
        nx, ny = c.normal
        P = h.P
        var_n = nx * nx * P[0, 0] + 2.0 * nx * ny * P[0, 1] + ny * ny * P[1, 1]
        need = (c.offset / inflate_sigmas) ** 2
        scale = float(need / var_n) if var_n > 0.0 and need > var_n else 1.0
        if scale > 1.0:  # P <- T P T^T, T stretching the position along n and the range errors by sqrt(scale)
            g = math.sqrt(scale)
            T = np.eye(len(h.x))
            T[:2, :2] += (g - 1.0) * np.outer(c.normal, c.normal)
            idx = [i for name, i in h.slot.items() if _range_error_slot(name)]
            T[idx, idx] = g
            P = T @ P @ T.T
        ph = P[:, 0] * nx + P[:, 1] * ny
        s = ph[0] * nx + ph[1] * ny + sigma * sigma
        k = ph / s
        h.x += k * (-c.offset)
        a = np.eye(len(k))  # I - K H, H nonzero in the position's two columns only
        a[:, 0] -= k * nx
        a[:, 1] -= k * ny
        P = a @ P @ a.T + (sigma * sigma) * np.outer(k, k)
        h.P = 0.5 * (P + P.T)
        return scale

    def _reanchor_heading(self, h: _Hypothesis) -> None:
        """x <- T x, P <- T P T^T + prior at the bias, T: yaw <- yaw + bias, bias <- 0. The headings measure yaw +
        bias only; the bias's walk takes up a yaw error that the ranges put in (issue 12zd), so after a contact, which
        shows the estimate wrong, the split goes back to the bias's prior (mean 0, heading_bias_sigma)."""
        j = h.slot.get(HEADING_BIAS)
        if j is None or h.heading_held:
            return
        T = np.eye(len(h.x))
        T[2, j] = 1.0
        T[j, j] = 0.0
        h.x = T @ h.x
        P = T @ h.P @ T.T
        P[j, j] = self.config.heading_bias_sigma ** 2
        h.P = 0.5 * (P + P.T)

    def start_at(self, t: float, pose, cov) -> None:
        """Start from a known pose (x, y, yaw) with its 3x3 covariance, instead of from the first ranges."""
        base = SelfTuningMixture(self.config.stated_sigma, memory=self.config.mixture_memory)
        h = self._with_odometry_errors(_Hypothesis(np.asarray(pose, float), np.asarray(cov, float), t, base))
        if self.config.heading_bias_from_start:  # a heading's bias is the start yaw's error: e_bias = -e_yaw
            j = self._add_bias(h, HEADING_BIAS, 0.0, 0.0)
            h.P[j, j] = h.P[2, 2]
            h.P[j, 2] = h.P[2, j] = -h.P[2, 2]
            h.heading_held = True
        self.bank = [h]
        self._pending = []
        self.held = []

    # --- outputs ------------------------------------------------------------------------------------
    def pose(self) -> tuple[np.ndarray, np.ndarray] | None:
        if not self.bank:
            return None
        h = max(self.bank, key=lambda b: b.loglik)
        return h.x[:3].copy(), h.P[:3, :3].copy()

    def bias(self) -> dict[str, float]:
        if not self.bank:
            return {}
        h = max(self.bank, key=lambda b: b.loglik)
        return {b: float(h.x[i]) for b, i in h.slot.items()
                if b not in (HEADING_BIAS, SCRUB, *MAP_OFFSET, *ODOMETRY_ERRORS) and not b.startswith(MAP_RESIDUAL)}

    @property
    def hypotheses(self) -> int:
        return len(self.bank)

    # --- EKF ----------------------------------------------------------------------------------------
    def _predict(self, h: _Hypothesis, t: float, vel: np.ndarray, var: np.ndarray) -> None:
        dt = t - h.t
        if dt <= 0.0:
            return
        x = h.x
        c, s = math.cos(x[2]), math.sin(x[2])
        v, w = vel[0], vel[2]
        if h.odo is not None:  # the odometry's systematic errors: v (1 + scale), w (1 + turn) + v curvature
            i_s, i_g, i_k = h.odo
            v, w = vel[0] * (1.0 + x[i_s]), vel[2] * (1.0 + x[i_g]) + vel[0] * x[i_k]
            spin_b = abs(vel[2]) * self.config.wheel_base  # |v_r - v_l|
            # a turn in place's wider base: w (1 - scrub spin), to first order
            scrubbed = vel[2] * spin_b / max(2.0 * abs(vel[0]), spin_b) if h.scrub is not None and spin_b > 0.0 else 0.0
            if scrubbed:
                w -= scrubbed * x[h.scrub]
        ax, ay = v * dt, vel[1] * dt
        x[0] += c * ax - s * ay
        x[1] += s * ax + c * ay
        x[2] += w * dt
        # F: d(x, y)/d yaw, and with the odometry's errors d(x, y)/d scale, d yaw/d (turn, curvature)
        f02, f12 = -s * ax - c * ay, c * ax - s * ay
        P = h.P
        if h.odo is None:
            P[0, :] += f02 * P[2, :]
            P[1, :] += f12 * P[2, :]
            P[:, 0] += f02 * P[:, 2]
            P[:, 1] += f12 * P[:, 2]
        else:
            d_s = vel[0] * dt
            f0s, f1s, f2g, f2k = c * d_s, s * d_s, vel[2] * dt, d_s
            P[0, :] += f02 * P[2, :] + f0s * P[i_s, :]
            P[1, :] += f12 * P[2, :] + f1s * P[i_s, :]
            P[2, :] += f2g * P[i_g, :] + f2k * P[i_k, :]
            if scrubbed:
                P[2, :] -= scrubbed * dt * P[h.scrub, :]
            P[:, 0] += f02 * P[:, 2] + f0s * P[:, i_s]
            P[:, 1] += f12 * P[:, 2] + f1s * P[:, i_s]
            P[:, 2] += f2g * P[:, i_g] + f2k * P[:, i_k]
            if scrubbed:
                P[:, 2] -= scrubbed * dt * P[:, h.scrub]
        qx, qy = var[0] * dt * dt, var[1] * dt * dt
        P[0, 0] += c * c * qx + s * s * qy
        P[1, 1] += s * s * qx + c * c * qy
        P[0, 1] += c * s * (qx - qy)
        P[1, 0] += c * s * (qx - qy)
        P[2, 2] += var[2] * dt * dt
        if len(x) > 3:
            idx = np.arange(3, len(x))
            P[idx, idx] += h.q[3:] * dt
        h.t = t

    def _with_odometry_errors(self, h: _Hypothesis) -> _Hypothesis:
        """The odometry's systematic errors as constant states of a new hypothesis, if configured."""
        sigmas = self.config.odometry_error_sigmas
        if any(sg > 0.0 for sg in sigmas):
            h.odo = tuple(self._add_bias(h, name, sg, 0.0) for name, sg in zip(ODOMETRY_ERRORS, sigmas))
            mean, sigma = self.config.turn_scrub
            if sigma > 0.0 and self.config.wheel_base > 0.0:
                h.scrub = self._add_bias(h, SCRUB, sigma, 0.0)
                h.x[h.scrub] = mean
        return h

    def _update(self, h: _Hypothesis, beacon: str, bx: float, by: float, r: float, var: float,
                correction: float, correction_var: float, dz: float = 0.0,
                correction_length: float = math.inf, correction_grad: tuple[float, float] = (0.0, 0.0),
                correction_spread: float = 0.0, offset_var: tuple[float, float] = (0.0, 0.0)) -> None:
        j = h.slot.get(beacon)
        if j is None:
            j = self._add_bias(h, beacon)
        m = self._map_residual(h, beacon, correction_var, correction_length) if correction_var > 0.0 else None
        x, P = h.x, h.P
        dx, dy = x[0] - bx, x[1] - by
        dist = math.sqrt(dx * dx + dy * dy + dz * dz)
        if dist < 1e-9:
            return
        ux, uy = dx / dist, dy / dist
        nu = r - dist - x[j] - correction
        gx, gy = correction_grad if correction_var > 0.0 else (0.0, 0.0)
        input_var = correction_spread if correction_var > 0.0 else 0.0
        mode = self.config.map_gradient
        if mode == "jacobian":  # h = |p - b| + e_b(p) + ..: d h / d p = u + grad e_b
            ux, uy = ux + gx, uy + gy
        elif mode == "input" and (gx or gy):  # e_b at an uncertain position: its variance g^T P_p g to R
            input_var += gx * gx * P[0, 0] + 2.0 * gx * gy * P[0, 1] + gy * gy * P[1, 1]
        cfg = self.config
        offset = offset_var if cfg.map_offset_from_map else (cfg.map_offset_sigma[0] ** 2, cfg.map_offset_sigma[1] ** 2)
        o = self._map_offset(h, offset) if correction_var > 0.0 and max(offset) > 0.0 else None
        x, P = h.x, h.P
        ph = P[:, 0] * ux + P[:, 1] * uy + P[:, j]  # P H^T with H = (ux, uy, 0, .., 1 at j, 1 at m)
        if m is not None:
            nu -= x[m]
            ph += P[:, m]
        if o is not None:  # the corrected range as from p + d: H at (d_x, d_y) = (ux, uy), the position's
            nu -= ux * x[o] + uy * x[o + 1]
            ph += P[:, o] * ux + P[:, o + 1] * uy
        s_state = (ph[0] * ux + ph[1] * uy + ph[j] + (ph[m] if m is not None else 0.0) + input_var
                   + (ph[o] * ux + ph[o + 1] * uy if o is not None else 0.0))
        mix = h.mixture
        sigma2 = mix.sigma ** 2
        var_k = sigma2 + s_state
        logl = np.log(mix.pi) - 0.5 * np.log(var_k) - 0.5 * (nu - mix.mu) ** 2 / var_k
        # the ufuncs' reductions and products themselves: ndarray.max/sum and np.outer are wrappers around them,
        # a few microseconds per range at four components
        top = np.maximum.reduce(logl)
        g = np.exp(logl - top)
        total = np.add.reduce(g)
        h.loglik += float(top + math.log(total)) - 0.5 * math.log(2.0 * math.pi)
        g /= total
        info = g / sigma2
        w = np.add.reduce(info)
        off = float(np.add.reduce(info * mix.mu) / w)
        s = s_state + 1.0 / w
        k = ph / s
        x += k * (nu - off)
        P -= k[:, None] * ph[None, :]
        P += P.T
        P *= 0.5
        mix.accumulate(nu, g)

    def _map_residual(self, h: _Hypothesis, beacon: str, v: float, length: float) -> int:
        """The slot of beacon's map-residual state, carried to the current position (the module's OU process)."""
        key = MAP_RESIDUAL + beacon
        k = h.slot.get(key)
        if k is None:
            k = self._add_bias(h, key, math.sqrt(v), 0.0)
        else:
            x0, y0, v0 = h.map_at[key]
            rho = math.exp(-math.hypot(h.x[0] - x0, h.x[1] - y0) / length)
            a = rho * min(1.0, math.sqrt(v / v0))
            h.x[k] *= a
            h.P[k, :] *= a
            h.P[:, k] *= a
            h.P[k, k] += v - a * a * v0
        h.map_at[key] = (float(h.x[0]), float(h.x[1]), v)
        return k

    def _map_offset(self, h: _Hypothesis, v: tuple[float, float]) -> int:
        """The slot of the map offset's x (y the next), carried to the current position with marginal variances v
        (x, y) here: per axis, as a map residual (the module's OU process), d <- a d + w, a = rho min(1, sqrt(v /
        v_0)), rho = exp(-s / map_offset_length) over the distance s since, var w = v - a^2 v_0 (with constant
        variances, (1 - rho^2) v)."""
        k = h.slot.get(MAP_OFFSET[0])
        if k is None:
            k = self._add_bias(h, MAP_OFFSET[0], math.sqrt(v[0]), 0.0)
            self._add_bias(h, MAP_OFFSET[1], math.sqrt(v[1]), 0.0)  # slot k + 1
        else:
            x0, y0, vx0, vy0 = h.offset_at
            rho = math.exp(-math.hypot(h.x[0] - x0, h.x[1] - y0) / self.config.map_offset_length)
            for i, var, var0 in ((k, v[0], vx0), (k + 1, v[1], vy0)):
                a = rho if var >= var0 else rho * math.sqrt(var / var0)
                h.x[i] *= a
                h.P[i, :] *= a
                h.P[:, i] *= a
                h.P[i, i] += (var - var0) + (1.0 - a * a) * var0
        h.offset_at = (float(h.x[0]), float(h.x[1]), v[0], v[1])
        return k

    def _add_bias(self, h: _Hypothesis, beacon: str, sigma: float | None = None, rate: float | None = None) -> int:
        cfg = self.config
        n = len(h.x)
        h.x = np.append(h.x, 0.0)
        P = np.zeros((n + 1, n + 1))
        P[:n, :n] = h.P
        P[n, n] = (cfg.bias_prior_sigmas * cfg.stated_sigma if sigma is None else sigma) ** 2
        h.P = P
        h.q = np.append(h.q, cfg.stated_sigma ** 2 / cfg.bias_drift_time if rate is None else rate)
        h.slot[beacon] = n
        return n

    def _prune(self) -> None:
        if len(self.bank) == 1:
            return
        best = max(b.loglik for b in self.bank)
        kept: list[_Hypothesis] = []
        # best first; a hypothesis that has converged onto a better one (same pose within its uncertainty) goes
        for b in sorted(self.bank, key=lambda h: -h.loglik):
            if b.loglik <= best - self.config.prune_nats:
                continue
            if any(_same_pose(b, k) for k in kept):
                continue
            kept.append(b)
        self.bank = kept

    # --- start --------------------------------------------------------------------------------------
    def _start_before(self, t: float) -> None:
        """Try the first fix once every range of the latest time stamp is in (all beacons of an epoch, not the
        first three of them: one NLOS range among three puts the fix metres off)."""
        ranges = [e for e in self._pending if e[0] == "range"]
        if ranges and t > ranges[-1][1]:
            self._try_start(ranges[-1][1])

    def start(self) -> None:
        """Try the first fix with what has arrived (at the end of a log)."""
        ranges = [e for e in self._pending if e[0] == "range"]
        if not self.bank and ranges:
            self._try_start(ranges[-1][1])

    def _try_start(self, t: float) -> None:
        cfg = self.config
        ranges = [e for e in self._pending if e[0] == "range" and e[1] >= t - cfg.init_window]
        if len({e[2] for e in ranges}) < cfg.min_beacons:
            return
        t0 = ranges[0][1]
        events = [e for e in self._pending if e[1] >= t0 or e[0] == "odom"]
        before = [e for e in events if e[0] == "odom" and e[1] <= t0]
        vel, var = (before[-1][2], before[-1][3]) if before else (np.zeros(3), np.full(3, 1.0))
        base = SelfTuningMixture(cfg.stated_sigma, memory=cfg.mixture_memory)
        bank = []
        for k in range(cfg.headings):
            yaw0 = -math.pi + 2.0 * math.pi * (k + 0.5) / cfg.headings
            fix = _multilaterate(ranges, t0, yaw0, events, cfg.stated_sigma)
            if fix is None:
                continue
            pos, cov = fix
            pose_cov = np.zeros((3, 3))
            pose_cov[:2, :2] = cov
            pose_cov[2, 2] = (math.pi / cfg.headings) ** 2
            bank.append(self._with_odometry_errors(_Hypothesis(np.array([pos[0], pos[1], yaw0]), pose_cov, t0,
                                                               base.copy())))
        if not bank:
            self._pending = [e for e in self._pending if e[1] > t0 - cfg.init_window]
            return
        self._pending = []
        self.bank = bank
        # replay what came since t0 through every hypothesis, each range predicted with the odometry of its time
        # (hold_for_odometry: the odometry's that covers it, the ranges after the last one held for the next)
        hold = cfg.hold_for_odometry and self._t_odom is not None
        for e in events:
            if e[0] == "odom":
                if e[1] > t0:
                    if self.held:
                        self._release(e[1], e[2], e[3])
                    for h in self.bank:
                        self._predict(h, e[1], e[2], e[3])
                    vel, var = e[2], e[3]
            elif hold and e[1] > t0:
                self.held.append((e[1], "range", e[2:]))
            else:
                for h in self.bank:
                    if e[1] > h.t:
                        self._predict(h, e[1], vel, var)
                    self._update(h, *e[2:])
                self.ranges_used += 1
        self._prune()


def _ambiguous(c: Contact, P: np.ndarray, inflate_sigmas: float) -> bool:
    """Whether the rival obstacle's likelihood is at least CONTACT_AMBIGUITY of the nearest's: exp(-(o_r^2 -
    o^2) / (2 s^2)) for offsets o, o_r, with s the position's sigma along the normal after the inflation."""
    if c.rival is None:
        return False
    nx, ny = c.normal
    var_n = max(nx * nx * P[0, 0] + 2.0 * nx * ny * P[0, 1] + ny * ny * P[1, 1], (c.offset / inflate_sigmas) ** 2)
    if var_n <= 0.0:
        return False
    return (c.rival ** 2 - c.offset ** 2) / (2.0 * var_n) <= -math.log(CONTACT_AMBIGUITY)


def _range_error_slot(name: str) -> bool:
    """Whether a state slot is a range's error: a beacon's bias, its map residual, or the map's offset."""
    if name in MAP_OFFSET:
        return True
    if name.startswith(MAP_RESIDUAL):
        return name != MAP_RESIDUAL + HEADING_BIAS
    return name not in (HEADING_BIAS, SCRUB, *ODOMETRY_ERRORS)


def _same_pose(a: _Hypothesis, b: _Hypothesis) -> bool:
    d = a.x[:2] - b.x[:2]
    yaw = math.atan2(math.sin(a.x[2] - b.x[2]), math.cos(a.x[2] - b.x[2]))
    return (float(d @ np.linalg.solve(a.P[:2, :2] + b.P[:2, :2], d)) < 1.0
            and yaw * yaw < a.P[2, 2] + b.P[2, 2])


def _dead_reckon_offsets(events: list[tuple], t0: float, yaw0: float, times: list[float]) -> np.ndarray:
    """Position at each of `times` minus the position at t0 by odometry started with heading yaw0."""
    odo = [(e[1], e[2]) for e in events if e[0] == "odom" and e[1] > t0]
    x = y = 0.0
    yaw = yaw0
    t = t0
    out = []
    i = 0
    for tq in times:
        while i < len(odo) and odo[i][0] <= tq:
            te, v = odo[i]
            dt = te - t
            x += (math.cos(yaw) * v[0] - math.sin(yaw) * v[1]) * dt
            y += (math.sin(yaw) * v[0] + math.cos(yaw) * v[1]) * dt
            yaw += v[2] * dt
            t = te
            i += 1
        out.append((x, y))
    return np.array(out)


def _multilaterate(ranges: list[tuple], t0: float, yaw0: float, events: list[tuple],
                   sigma: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Robust Gauss-Newton position at t0 from the first ranges (Cauchy weights, several starts)."""
    off = _dead_reckon_offsets(events, t0, yaw0, [e[1] for e in ranges])
    b = np.array([[e[3], e[4]] for e in ranges]) - off
    # corrected by the range-error map, if any; projected on the floor (e[9]: the beacon's height above the receiver)
    r = np.sqrt(np.maximum(np.array([(e[5] - e[7]) ** 2 - e[9] ** 2 for e in ranges]), 0.0))
    centre = b.mean(axis=0)
    spread = max(float(np.max(np.abs(b - centre))), 1.0)
    best = None
    scale = 3.0 * sigma
    for start in (centre, centre + [spread, 0], centre - [spread, 0], centre + [0, spread], centre - [0, spread]):
        p = np.array(start, float)
        for _ in range(30):
            d = p - b
            dist = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
            e = r - dist
            w = 1.0 / (1.0 + (e / scale) ** 2)
            J = d / dist[:, None]
            H = (J * w[:, None]).T @ J
            if np.linalg.cond(H) > 1e8:
                break
            step = np.linalg.solve(H, (J * w[:, None]).T @ e)
            p = p + step
            if np.max(np.abs(step)) < 1e-6:
                break
        d = p - b
        dist = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
        e = r - dist
        cost = float(np.sum(np.log1p((e / scale) ** 2)))
        J = d / dist[:, None]
        H = J.T @ J
        if np.linalg.cond(H) > 1e8:
            continue
        if best is None or cost < best[0]:
            # covariance from the (Cauchy-weighted) spread of the residuals, not from the stated sigma: the first
            # ranges may hold NLOS, and a too confident start makes the mixture call later ranges outliers; a
            # blunder itself must not inflate it (a huge P lets the blunder pull the state)
            w = 1.0 / (1.0 + (e / scale) ** 2)
            spread = max(sigma, float(np.sqrt(np.sum(w * e * e) / np.sum(w))))
            best = (cost, p, np.linalg.inv(H) * 4.0 * spread ** 2)
    return None if best is None else (best[1], best[2])
