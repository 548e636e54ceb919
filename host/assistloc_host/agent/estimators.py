"""The estimator variants of the thesis tables, run side by side on the same measurements."""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from assistloc_host.localization import BeaconTable, FusionConfig, FusionEKF, PoseEstimate
from assistloc_host.localization.magnetic_map import MagneticMap
from assistloc_host.ranging.error_map import RangeErrorMap
from assistloc_host.nav.occupancy import OccupancyMap
from assistloc_host.ranging.contact import obstacle_points
from assistloc_host.ranging.range_filter import (ContactUpdate, RangeFilterConfig, RangeLocalizer,
                                                 odometry_error_sigmas, turn_scrub)

# Fusion variants: which EKF inputs each one takes (names of default_sensors()).
FUSION_SENSORS = {
    "odom_mag": ("odometry", "magnetometer"),
    "odom_mag_got": ("odometry", "magnetometer", "got"),
    "odom_mag_patched": ("odometry", "magnetometer", "got_patched"),
    "slam_fused": ("odometry", "magnetometer", "got", "slam"),
}
# Variants that are a sensor's own output rather than a filter.
DIRECT_VARIANTS = ("slam", "got_raw", "got_patched")
# Tightly coupled variants (a RangeLocalizer fed each GoT range): True if it takes the lead's maps (range errors,
# and the magnetic map for its heading).
RANGE_VARIANTS = {"odom_mag_ranges": False, "odom_mag_ranges_assisted": True, "odom_mag_ranges_fast_bias": False,
                  "odom_mag_ranges_wheel_errors": False}
# A range variant's own bias drift time (s), where it is not RangeFilterConfig's: see CHECK_VARIANTS.
RANGE_BIAS_DRIFT_S = {"odom_mag_ranges_fast_bias": 3.0}
# Range variants that carry the odometry's systematic errors (wheel radii, wheelbase) as states. The assisted one:
# with the map's corrections the ranges observe them (captured runs replayed, bench/range_replay.py: thesis-maze
# seeds 1-2 and warehouse-long seed 1, all six clients better, 0.005-0.012 m). Not the unassisted one: without a
# map its per-beacon bias states trade with a distance scale, and on the same replays it is mixed (3 of 6 worse,
# thesis-maze seed 2 client2 0.029 -> 0.040 m); it is what the clients steer by and the lead's reference check.
# So that the map, not the states, is what the assisted filter is credited with, the unassisted filter with the
# same states runs beside it as one more baseline (`odom_mag_ranges_wheel_errors`, in report/assisted.py's
# UNASSISTED: the best unassisted estimator is the best of all of them).
RANGE_ODOMETRY_STATES = ("odom_mag_ranges_assisted", "odom_mag_ranges_wheel_errors")


# How the assisted variant's range model takes the map's slope (RangeFilterConfig.map_gradient, .map_spread). Measured
# on replays (docs/localization.md, "The range-error map in the measurement model"): ("input", "sigma") better on
# all four warehouse-long clients of seeds 1-2, worse by 0.6-0.9 mm on thesis-maze `client` of seeds 1-2; mixed, so
# off by default. End to end in today's world (docs/localization.md, issue 12zg): the map's own slope worse on
# warehouse-small seed 1 and ("jacobian", "sigma") on every thesis-maze client; ("jacobian", "detour"), the detour
# mean's slope alone, removes warehouse-small seed 4's stalls but is worse on seed 5 and on 8 of warehouse-long's 10
# clients (two new stalls); with FingerprintConfig.detour_per_obstacle as well, 15 of 16 warehouse-small clients
# better over seeds 1-8 but a warehouse-long client stalling at 3 of 7 seeds: mixed, off.
ASSISTED_MAP_GRADIENT = ("off", "cells")
# Whether the assisted variant carries the map's reference offset with the variances the map's cells carry
# (RangeFilterConfig.map_offset_from_map). Measured on replays and end to end (docs/localization.md, "The map's
# reference covariance per cell"): mixed, so off.
ASSISTED_MAP_OFFSET = False
# Whether the assisted variant takes a heading's bias at the start spot as the start yaw's error
# (RangeFilterConfig.heading_bias_from_start). Measured on replays (docs/localization.md, "What holds the
# exact-input client off"): mixed, so off.
ASSISTED_HEADING_FROM_START = False
# The assisted variant's mapped heading: its bias state's prior the map's variance at the calibration spot
# (RangeFilterConfig.heading_bias_from_map), and the position's uncertainty through the map's slope in its variance
# (.heading_map_spread). Measured on replays and end to end (docs/localization.md, "The magnetic map's heading as
# the client takes it"): mixed, so off.
ASSISTED_HEADING_FROM_MAP = False
ASSISTED_HEADING_SPREAD = False
# The assisted variant's mapped heading's white variance times this (RangeFilterConfig.heading_sensor_scale: the
# calibration's scatter misses the motors' field while driving). With ASSISTED_MAP_GRADIENT ("jacobian", "detour") and
# FingerprintConfig.detour_per_obstacle, 4.0 removes the pair's three warehouse-long stalls and no client of
# warehouse-long 1-7 and warehouse-small 1-5 stalls; 21 of 24 clients better than main, 17 of 24 better than the pair
# (docs/localization.md, issue 12zh), but 7 of 10 thesis-maze clients worse by 1.6-4.2 mm: mixed, so 1.0 (off).
ASSISTED_HEADING_SENSOR_SCALE = 1.0
# Every robot's magnetometer samples less its motors' field: the currents from ODOM's duty and counts and the battery
# voltage, times a coupling per motor identified on an excitation after the calibration spin (agent.core.CAL_EXCITE_S,
# localization.motor_field; docs/localization.md, issue 12zi). End to end on warehouse-long 3, 4, 7, thesis-maze 1-5 and
# warehouse-small 1-5: 15 of 26 clients better, 11 worse (the 6 s it adds alone moves clients as much): mixed, so off.
MOTOR_FIELD_COMPENSATION = False
# The assisted variant's map refused while it disagrees with its twin (RangeFilterConfig.twin_gate, twin_gate_time):
# the unassisted filter with the same states, run beside it (TWIN). Measured on replays (docs/localization.md,
# "thesis-maze seeds 3-5"): at 2, thesis-maze seeds 1-5 better or equal on all ten clients (seed 3 `client` 0.059 ->
# 0.047 m), warehouse-long seeds 1-2 worse on all four (0.088 -> 0.181 m: there the twin is the unreliable one); off.
ASSISTED_TWIN_GATE = (0.0, 10.0)
TWIN = {"odom_mag_ranges_assisted": "odom_mag_ranges_wheel_errors"}
# Every range variant holds a range or heading later than the last odometry until the odometry covering its time has
# come, and predicts to it with that interval's velocity (RangeFilterConfig.hold_for_odometry): the agent gives the
# filters one mean twist per FUSION_PERIOD, and a measurement inside an interval was predicted to with the previous
# one's (docs/localization.md, issue 12zk). The fusion EKFs do not share the defect: their velocity is a state,
# measured at the interval's middle. Rocking in place, the yaw stays on the odometry's (+1.49 deg off without);
# end to end thesis-maze 1-5 2 clients better, 7 worse, warehouse-small 1-5 5 / 5 with two more stalls: mixed, off
RANGE_HOLD_FOR_ODOMETRY = False


def range_config(variant: str, base: RangeFilterConfig, wheel_base: float) -> RangeFilterConfig:
    """The RangeFilterConfig of one range variant of a robot with this nominal wheelbase (m)."""
    if variant in RANGE_BIAS_DRIFT_S:
        base = replace(base, bias_drift_time=RANGE_BIAS_DRIFT_S[variant])
    if RANGE_HOLD_FOR_ODOMETRY:
        base = replace(base, hold_for_odometry=True)
    if RANGE_VARIANTS[variant]:
        base = replace(base, map_gradient=ASSISTED_MAP_GRADIENT[0], map_spread=ASSISTED_MAP_GRADIENT[1],
                       map_offset_from_map=ASSISTED_MAP_OFFSET, heading_bias_from_start=ASSISTED_HEADING_FROM_START,
                       heading_bias_from_map=ASSISTED_HEADING_FROM_MAP, heading_map_spread=ASSISTED_HEADING_SPREAD,
                       heading_sensor_scale=ASSISTED_HEADING_SENSOR_SCALE,
                       twin_gate=ASSISTED_TWIN_GATE[0], twin_gate_time=ASSISTED_TWIN_GATE[1])
    if variant in RANGE_ODOMETRY_STATES:
        base = replace(base, odometry_error_sigmas=odometry_error_sigmas(wheel_base),
                       turn_scrub=turn_scrub(wheel_base), wheel_base=wheel_base)
    return base

ROLE_VARIANTS = {
    "lead": ("odom_mag", "odom_mag_got", "odom_mag_ranges", "odom_mag_ranges_fast_bias", "slam_fused", "slam",
             "got_raw", "got_patched"),
    "client": ("odom_mag", "odom_mag_got", "odom_mag_patched", "odom_mag_ranges", "odom_mag_ranges_wheel_errors",
               "odom_mag_ranges_assisted", "got_raw", "got_patched"),
}
# The lead estimate each fingerprint reference setting (FingerprintConfig.reference) measures GoT against.
REFERENCE_VARIANT = {"fused_slam": "slam_fused", "fused": "odom_mag_got", "odometry": "odom_mag"}
# The lead checks its SLAM-fused reference against this filter before it maps a sample (agent/reference.py): it
# never sees the SLAM, so a scan match that slid or jumped shows as a disagreement beyond both covariances. Not
# the GoT-fix filter: its fixes' errors last tens of seconds and are fused as white noise, so its covariance is
# too small for the test (thesis-maze seeds 1-2: it refused most of the lead's samples, the assisted clients
# went 0.04-0.05 -> 0.15-0.34 m).
# Two of them, and a reference is refused only when it disagrees with both: the range filter (a nearly constant bias
# per beacon: accurate, but too sure where an NLOS detour changes with the place: warehouse-long, NEES 30, 76 % of
# the checks of a 0.055 m SLAM reference failed) and the same filter with a bias that may drift one stated sigma in
# 3 s (honest there, NEES 4.7, but it loses the lead where a free bias trades with the position: thesis-maze seed 1,
# 0.057 -> 0.40 m RMS). In each world one of them agrees with a good reference.
CHECK_VARIANTS = ("odom_mag_ranges", "odom_mag_ranges_fast_bias")
# The client's fix-domain patch takes its prior (which alternative, which cell) from this filter when it runs.
PATCH_PRIOR_VARIANT = "odom_mag_patched"
# What a robot runs with `estimators = "drive"` (a deployed robot): the estimate it steers by, the lead's
# fingerprint reference, and the sensors' own outputs; "compare" (the default, the experiment) runs ROLE_VARIANTS.
ESTIMATOR_SETS = ("compare", "drive")


def role_variants(role: str, estimators: str, reference: str) -> tuple[str, ...]:
    """The estimator variants a robot of this role runs."""
    if estimators == "compare":
        return ROLE_VARIANTS[role]
    own = (DRIVE_VARIANT[role],) + ((REFERENCE_VARIANT[reference], "slam", *CHECK_VARIANTS) if role == "lead" else ())
    return tuple(dict.fromkeys(own + ("got_raw", "got_patched")))


# The estimate each role steers by and reports as its position. A client steers by the tightly coupled range
# filter: the loosely coupled GoT filters lose the route in the honest worlds (their fixes carry errors that last
# tens of seconds, and the gate then refuses the fixes that would pull them back; both thesis-maze clients stuck
# at a wall before their first waypoint). The one with the lead's maps: steering by its unassisted twin, both
# warehouse-long seed 1 clients stopped at a shelf on the occupancy-map routes (53 s and 1,164 s into their shift;
# the twin's error 0.2-0.3 m RMS, NEES 12-13), by this one both drove their 30 minutes; on thesis-maze seeds 1-3
# the assisted RMSE went 0.0451/0.0406, 0.0448/0.0366, 0.0397/0.0281 -> 0.0504/0.0308, 0.0449/0.0344,
# 0.0354/0.0277 m (docs/localization.md). Without maps (none shared yet) it is the twin with the wheel-error states.
DRIVE_VARIANT = {"lead": "slam_fused", "client": "odom_mag_ranges_assisted"}


# Rows a deployed robot keeps per track (10 min at the agent's 10 Hz record rate): what the live view draws; an
# experiment keeps the whole run for its report.
DRIVE_TRACK_ROWS = 6000


class Track:
    """A time series of (t, x, y, yaw) positions of one estimator. With `keep`, only the newest `keep` rows stay;
    row numbers count every row ever added, so a reader asking `since(n)` gets the rows it has not seen yet."""

    def __init__(self, keep: int | None = None) -> None:
        self._rows: deque[tuple[float, float, float, float]] = deque(maxlen=keep)
        self.added = 0  # rows ever added: the number of the next row

    def add(self, t: float, x: float, y: float, yaw: float = float("nan")) -> None:
        self._rows.append((t, x, y, yaw))
        self.added += 1

    def __len__(self) -> int:
        """The rows kept."""
        return len(self._rows)

    def array(self) -> np.ndarray:
        return np.asarray(self._rows, dtype=float).reshape(-1, 4)

    def since(self, start: int) -> list[tuple[float, float, float, float]]:
        """The kept rows numbered start and later (a copy: the track keeps growing)."""
        rows = self._rows
        n = min(max(self.added - start, 0), len(rows))
        return [rows[i] for i in range(len(rows) - n, len(rows))]  # indexed from the new end: O(n), not O(kept)


class RangeEstimator:
    """The tightly coupled filter of the issue: `RangeLocalizer` fed odometry, the calibrated magnetometer's
    heading and every GoT range as it arrives. With a range-error map, a range is corrected by e_b at the
    predicted receiver position and the map's variance is added to R (far from the lead's data that variance is
    the map's prior, so an unmapped place costs the range its weight, not the estimate its accuracy). With a
    magnetic map (once fitted), its heading is the map's: angle of the mapped field at the position minus the
    angle of the measured body-frame field, with the map's and the sensor's variance; the compass heading then
    goes unused. `heading_reference` (x, y, reference yaw of north): where the magnetometer's calibration took
    its heading reference (the start pose) and the field direction it assumed there; the mapped field there
    replaces that assumption (the offset the calibration spot's anomaly left, and the lead's)."""

    def __init__(self, beacons: BeaconTable, receiver_z: float, receiver_xy: tuple[float, float],
                 config: RangeFilterConfig, heading_var: float, error_map: RangeErrorMap | None = None,
                 magnetic_map: MagneticMap | None = None, diagnostics: bool = True) -> None:
        """`diagnostics`: keep every heading, mapped field, range and recorded pose for the report. A deployed
        robot (`estimators = "drive"`) runs for days and keeps none: they grow by about 50 rows a second."""
        self.beacons = beacons
        self.receiver_z = receiver_z
        self.receiver_xy = receiver_xy
        self.heading_var = heading_var
        self.error_map = error_map
        self.magnetic_map = magnetic_map
        self.filter = RangeLocalizer(config)
        log = list if diagnostics else (lambda: deque(maxlen=0))  # maxlen 0: appends are dropped
        self.headings: list[tuple[float, float, float]] = log()  # (t, yaw, variance) of every heading given
        # (t, yaw, variance, b_x, b_y) of every heading the magnetic map gave, with the field it came from
        self.mapped: list[tuple[float, float, float, float, float]] = log()
        self.heading_reference: tuple[float, float, float] | None = None
        self._offset: tuple[int, float, float] | None = None  # (map version, offset, its variance)
        self.history: list[tuple[float, ...]] = log()  # (t, x, y, yaw, Pxx, Pxy, Pyy) at every record
        self.ranges: list[tuple[float, int, float, float, float]] = log()  # (t, beacon, range, correction, its var)
        self.twist = (0.0, 0.0)  # the last odometry twist (v, w): velocity is an input here, not a state
        # the unassisted filter run beside this one, fed first (RangeFilterConfig.twin_gate); the averaged
        # disagreement (t, mean squared Mahalanobis distance) and the ranges that went in uncorrected for it
        self.twin: RangeEstimator | None = None
        self._disagreement: tuple[float, float] | None = None
        self.refused = 0
        self.contacts: list[tuple[float, ContactUpdate | None]] = []  # every contact given (`contact`)

    @property
    def started(self) -> bool:
        return self.filter.pose() is not None

    def contact(self, t: float, occupancy: OccupancyMap, robot_radius: float, reach: float,
                reanchor_heading: bool = False) -> ContactUpdate | None:
        """The wheels stalled while driving forward: the footprint (a disc of robot_radius) touches an occupied cell
        of this map in front (`RangeLocalizer.contact`: its centre robot_radius + half a cell from the cell's centre,
        sigma one cell), among the cells within `reach` (m) of the estimate. None (nothing changed) if there is no
        such cell or no estimate yet, `ContactUpdate.ambiguous` (nothing changed either) if the other side's obstacle
        was nearly as likely; every contact given is kept in `contacts` as (t, what it did). reanchor_heading: see
        `RangeLocalizer.contact`."""
        now = self.filter.pose()
        if now is None:
            return None
        (x, y, _), _ = now
        res = occupancy.resolution
        got = self.filter.contact(t, obstacle_points(occupancy, x, y, reach), robot_radius + 0.5 * res, res, reach,
                                  reanchor_heading=reanchor_heading)
        self.contacts.append((t, got))
        return got

    def start(self, t: float, pose, cov) -> None:
        self.filter.start_at(t, pose, cov)

    def odometry(self, t_end: float, v: float, w: float, cov: np.ndarray) -> None:
        """Mean twist over the interval ending at t_end; the lateral velocity is zero with the forward variance's
        order (wheel slip sideways is what the nonholonomic constraint does not know)."""
        self.twist = (float(v), float(w))
        self.filter.odometry(t_end, (v, 0.0, w), (cov[0, 0], cov[0, 0] + 1e-6, cov[1, 1]))

    def _mapped(self) -> bool:
        return self.magnetic_map is not None and self.magnetic_map.ready

    def heading(self, t: float, yaw: float) -> None:
        """The compass heading (calibrated magnetometer), unless the magnetic map gives the heading."""
        if self._mapped():
            return
        self.headings.append((t, yaw, self.heading_var))
        self.filter.heading(t, yaw, self.heading_var)

    def field(self, t: float, bx: float, by: float, field_var: float) -> None:
        """The calibrated body-frame field (gauss, per-component variance): a heading against the magnetic map at
        the filter's position."""
        now = self.filter.pose() if self._mapped() else None
        if now is None:
            return
        (x, y, _), cov = now
        m = self.magnetic_map
        h = m.heading_parts(x, y, bx, by, field_var)
        if h is not None:
            offset, offset_var = self._reference_offset()
            yaw, map_var = math.remainder(h[0] - offset, math.tau), h[1]
            sensor_var = h[2] * self.filter.config.heading_sensor_scale
            if self.filter.config.heading_map_spread:
                # the position's uncertainty through the map's slope (white: the range map's "input" rule)
                g = m.angle_gradient(x, y)
                sensor_var += g[0] * g[0] * cov[0, 0] + 2.0 * g[0] * g[1] * cov[0, 1] + g[1] * g[1] * cov[1, 1]
            self.headings.append((t, yaw, map_var + sensor_var))
            self.mapped.append((t, yaw, map_var + sensor_var, bx, by))
            # the map's error is the place's: a state along the path, as for the range map's residual
            self.filter.heading(t, yaw, sensor_var, correction_var=map_var,
                                correction_length=m.residual_length_heading(),
                                bias_var=offset_var if self.heading_reference is not None else None)

    def _reference_offset(self) -> tuple[float, float]:
        """angle(F(reference spot)) - the north the calibration assumed there: what the calibration's mounting
        yaw holds beyond the mounting (0 without a reference; the heading-bias state then takes it), and the
        map's variance of that angle there. A new map version moves it: the heading-bias state is told by how much
        its reference's error may have changed (`RangeLocalizer.heading_reference_moved`)."""
        m = self.magnetic_map
        if self.heading_reference is None:
            return 0.0, 0.0
        if self._offset is None or self._offset[0] != m.version:
            x0, y0, north = self.heading_reference
            a, v = m.angle(x0, y0)
            if self._offset is not None:
                self.filter.heading_reference_moved(v)
            self._offset = (m.version, a - north, v)
        return self._offset[1], self._offset[2]

    def range(self, t: float, beacon_id: int, r: float, var: float) -> None:
        b = self.beacons.get(beacon_id)
        now = self.filter.pose()
        if b is None or now is None:
            return
        (x, y, yaw), _ = now
        ox, oy = self.receiver_xy
        c, s = math.cos(yaw), math.sin(yaw)
        rx, ry = c * ox - s * oy, s * ox + c * oy  # receiver offset in the map frame
        corr, corr_var, length, grad, spread = 0.0, 0.0, math.inf, (0.0, 0.0), 0.0
        cfg = self.filter.config
        refused = self.twin is not None and cfg.twin_gate > 0.0 and self._disagrees(t, now)
        if refused and self.error_map is not None:
            self.refused += 1
        if self.error_map is not None and not refused:
            if cfg.map_gradient != "off" and cfg.map_spread == "sigma":
                got = self.error_map.correction_spread(str(beacon_id), x + rx, y + ry, now[1][:2, :2])
                if got is not None:
                    corr, corr_var, length, grad, spread = got
            else:
                corr, corr_var, length = self.error_map.correction(str(beacon_id), x + rx, y + ry)
                if corr_var > 0.0 and cfg.map_gradient != "off":
                    slope = (self.error_map.detour_gradient if cfg.map_spread == "detour"
                             else self.error_map.correction_gradient)
                    grad = slope(str(beacon_id), x + rx, y + ry)
        offset_var = (0.0, 0.0)
        if corr_var > 0.0 and cfg.map_offset_from_map:
            ref = self.error_map.reference_cov(x + rx, y + ry)
            if ref is not None:
                offset_var = (ref[0], ref[2])
        self.ranges.append((t, beacon_id, r, corr, corr_var))
        # the filter's position is base_link's: a beacon moved by -offset is at the same range from it (and the
        # correction's gradient in the receiver's position is the one in base_link's at a fixed heading)
        self.filter.range(t, str(beacon_id), b.x - rx, b.y - ry, r, var, corr, corr_var, b.z - self.receiver_z,
                          length, grad, spread, offset_var)

    def _disagrees(self, t: float, now: tuple[np.ndarray, np.ndarray]) -> bool:
        """Whether this position and the twin's disagree: d^T (P + P_twin)^-1 d of their difference d (the sum of
        covariances: they share every input, so the loose side), its exponential mean over twin_gate_time seconds,
        beyond twin_gate."""
        other = self.twin.filter.pose()
        if other is None:
            return False
        d = now[0][:2] - other[0][:2]
        d2 = float(d @ np.linalg.solve(now[1][:2, :2] + other[1][:2, :2], d))
        cfg = self.filter.config
        if self._disagreement is not None:
            t0, mean = self._disagreement
            w = math.exp(-max(t - t0, 0.0) / cfg.twin_gate_time)
            d2 = w * mean + (1.0 - w) * d2
        self._disagreement = (t, d2)
        return d2 > cfg.twin_gate

    def pose_at(self, t: float) -> PoseEstimate:
        (x, y, yaw), P = self.filter.pose()
        cov = np.zeros((5, 5))
        cov[:3, :3] = P
        cov[3, 3] = cov[4, 4] = 1.0
        return PoseEstimate(t, float(x), float(y), float(yaw), *self.twist, cov)


class EstimatorBank:
    """One FusionEKF per fusion variant, each given only its own inputs; tracks of every variant."""

    def __init__(self, variants: tuple[str, ...], base: FusionConfig,
                 ranging: Callable[[bool], RangeEstimator] | None = None, track_rows: int | None = None) -> None:
        """`ranging(variant)` makes the tightly coupled estimators of the RANGE_VARIANTS asked for; `track_rows`:
        the rows each track keeps (None: all)."""
        unknown = set(variants) - set(FUSION_SENSORS) - set(DIRECT_VARIANTS) - set(RANGE_VARIANTS)
        if unknown:
            raise ValueError(f"unknown estimator variants {sorted(unknown)}")
        self.base = base
        self.filters: dict[str, FusionEKF] = {}
        self.ranging: dict[str, RangeEstimator] = {}
        for v in variants:
            if v in FUSION_SENSORS:
                sensors = {s: base.sensors[s] for s in FUSION_SENSORS[v]}
                self.filters[v] = FusionEKF(replace(base, sensors=sensors))
            elif v in RANGE_VARIANTS:
                if ranging is None:
                    raise ValueError(f"estimator variant {v!r} needs the GoT beacons (no ranging factory given)")
                self.ranging[v] = ranging(v)
        for v, twin in TWIN.items():  # a gated variant gets its twin, and its inputs after the twin's
            est = self.ranging.get(v)
            if est is not None and twin in self.ranging and est.filter.config.twin_gate > 0.0:
                est.twin = self.ranging[twin]
                self.ranging[v] = self.ranging.pop(v)
        self.tracks: dict[str, Track] = {v: Track(track_rows) for v in variants}

    def process(self, t: float, sensor: str, z, R=None) -> dict[str, str]:
        """Feed one measurement to every filter that takes it; outcome per variant."""
        return {v: f.process(t, sensor, z, R) for v, f in self.filters.items() if sensor in f.config.sensors}

    def range_odometry(self, t0: float, t1: float, v: float, w: float, cov: np.ndarray) -> None:
        """The mean twist over (t0, t1] to the tightly coupled estimators (started at the prior at t0)."""
        for est in self.ranging.values():
            if not est.started:
                est.start(t0, self.base.initial_state[:3], np.diag(self.base.initial_covariance[:3]))
            est.odometry(t1, v, w, cov)

    def range_heading(self, t: float, yaw: float) -> None:
        for est in self.ranging.values():
            est.heading(t, yaw)

    def range_field(self, t: float, bx: float, by: float, field_var: float) -> None:
        """The calibrated body-frame field to the tightly coupled estimators that hold a magnetic map."""
        for est in self.ranging.values():
            est.field(t, bx, by, field_var)

    def range(self, t: float, beacon_id: int, r: float, var: float) -> None:
        """One GoT range (m) of one beacon, heard at t, to every tightly coupled estimator."""
        for est in self.ranging.values():
            est.range(t, beacon_id, r, var)

    def pose(self, t: float, variant: str) -> PoseEstimate:
        """The variant's estimate at t; its prior (initial state and covariance) before any measurement."""
        est = self.ranging.get(variant)
        if est is not None and est.started:
            return est.pose_at(t)
        f = self.filters.get(variant)
        if f is None or not f.started:
            c = self.base
            return PoseEstimate(t, *c.initial_state, np.diag(c.initial_covariance))
        return f.pose_at(t)

    def record(self, t: float) -> None:
        """Append every filter's estimate at t to its track."""
        for v, f in self.filters.items():
            p = f.pose_at(t)
            self.tracks[v].add(t, p.x, p.y, p.yaw)
        for v, est in self.ranging.items():
            if est.started:
                p = est.pose_at(t)
                self.tracks[v].add(t, p.x, p.y, p.yaw)
                est.history.append((t, p.x, p.y, p.yaw, p.cov[0, 0], p.cov[0, 1], p.cov[1, 1]))
