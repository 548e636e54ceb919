"""The functional core of one robot's agent.

Device messages, lidar revolutions and fingerprint data go in with their timestamps; wheel commands, pose
estimates, fingerprint samples and tracks come out. No clock, port, socket or thread in here: the shells
(`shell.py` for a real robot, `assistloc_host.experiment` for the lockstep simulation) feed it.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace

import numpy as np

from assistloc_host.agent.config import AgentConfig
from assistloc_host.agent import estimators
from assistloc_host.agent.estimators import (CHECK_VARIANTS, DRIVE_TRACK_ROWS, DRIVE_VARIANT, PATCH_PRIOR_VARIANT,
                                             RANGE_VARIANTS, REFERENCE_VARIANT, EstimatorBank, RangeEstimator, Track,
                                             range_config, role_variants)
from assistloc_host.agent.reference import ReferenceCheck
from assistloc_host.fingerprint.map import FingerprintMap
from assistloc_host.localization.magnetic_map import MagneticMap
from assistloc_host.ranging.error_map import RangeErrorMap
from assistloc_host.ranging.range_filter import RangeFilterConfig
from assistloc_host.link.codec import Message
from assistloc_host.localization import (
    MagCalibration,
    MagCalibrationError,
    Multilaterator,
    RangeWindow,
    WheelOdometry,
    default_config,
)
from assistloc_host.localization.mag_spin import SPINNING, MagSpinCalibration
from assistloc_host.localization.motor_field import MotorCurrents
from assistloc_host.nav.diff_drive import DiffDrive
from assistloc_host.nav.go_to_point import GoToPoint
from assistloc_host.nav.navigator import NavigatorConfig, Navigator
from assistloc_host.nav.occupancy import OccupancyMap
from assistloc_host.ranging.detour_mean import AMPLITUDES, OPEN_AMPLITUDES, DetourMean
from assistloc_host.nav.pure_pursuit import PurePursuit, PurePursuitLimits
from assistloc_host.slam.geometry import compose, inverse, transform_points
from assistloc_host.slam.mapper import Slam

log = logging.getLogger(__name__)

# Start-up magnetometer calibration: hold still (heading reference at the known start pose), then spin.
CAL_HOLD_S = 0.6
CAL_TURN_RATE = 0.5  # rad/s
# With estimators.MOTOR_FIELD_COMPENSATION: the excitation after the spin that identifies the motors' field (s)
CAL_EXCITE_S = 6.0

# Odometry (100 Hz) and magnetometer (75 Hz) reach the filters averaged over this period: the thesis ran its
# EKF at 50 Hz, and fewer, less noisy updates cost the estimator bank a third of the time.
FUSION_PERIOD = 0.04
# s: the navigator's stall check uses the encoders' twist only while it is this fresh (20 odometry periods);
# silent encoders leave it to the distance-to-waypoint check
ODOM_FRESH_S = 0.2

# s: the lead records range errors only while its SLAM reference has a scan this recent (a few RPLidar A1
# revolutions at 5.5 Hz); parked with its lidar stopped, its pose drifted to 0.13 m RMS (thesis-maze seed 1,
# 0.019 m while mapping), and every ping then measured that drift into the map
REFERENCE_SCAN_AGE_S = 1.0
UNMOVED = 1e-9  # m, rad: a scan's optimised pose this close to its online one did not move (optimised_poses)
PRIOR_WIDEN = np.eye(2) * 0.1**2  # m^2 added to the filter covariance handed to the GoT solver
# m: a contact (NavConfig.contact_update) is looked for among the map's occupied cells this far from the estimate. The
# stalls it is for put the estimate 0.82-1.14 m from the truth, the footprint's 0.15 m beyond that (docs/localization.md,
# issue 12za): 1.5 m holds them with a margin; farther, the obstacle touched is anyone's guess
CONTACT_REACH = 1.5

STARTING, CALIBRATING, READY = "starting", "calibrating", "ready"


@dataclass
class WheelCommand:
    left: float  # rad/s
    right: float
    timeout_s: float


@dataclass
class AgentCounters:
    odom: int = 0
    mag: int = 0
    got_packets: int = 0
    fixes: int = 0
    fixes_refused: dict[str, int] = field(default_factory=dict)
    scans: int = 0
    fingerprint_samples: int = 0
    board_resets: int = 0
    # lead: range pings and field samples not mapped because its reference failed its check (ReferenceCheck)
    reference_refused: int = 0


class RobotAgent:
    """One robot: odometry, magnetometer, GoT multilateration, the estimator bank, SLAM and fingerprinting
    (lead), patching (client), and navigation along goal nodes."""

    def __init__(self, cfg: AgentConfig, fingerprints: FingerprintMap | None = None,
                 range_map: RangeErrorMap | None = None, magnetic_map: MagneticMap | None = None) -> None:
        self.cfg = cfg
        # lead: the per-beacon range-error map and the magnetic map it records; client: its replicas of the lead's
        # (empty: prior only; an unfitted magnetic map gives no heading)
        self.range_map = range_map if range_map is not None else RangeErrorMap()
        if cfg.fingerprint.reference_drift and math.isinf(self.range_map.config.max_pose_share):
            # a reference widened by the drift maps only the pings its slide leaves sure (RangeErrorMapConfig)
            self.range_map.config = replace(self.range_map.config, max_pose_share=1.0)
        if cfg.fingerprint.detour_variance and not self.range_map.config.detour_variance:
            self.range_map.config = replace(self.range_map.config, detour_variance=True)
        self.magnetic_map = magnetic_map if magnetic_map is not None else MagneticMap()
        self.role = cfg.role
        self.counters = AgentCounters()
        self.odometry = WheelOdometry(cfg.odometry)
        self.window = RangeWindow(temperature_c=cfg.temperature_c)
        self.solver = Multilaterator(cfg.beacons, receiver_z=cfg.receiver_z, range_sigma=cfg.range_sigma,
                                     min_range=cfg.range_gate[0], max_range=cfg.range_gate[1])
        # (x, y, north yaw) where the calibration took its heading reference (the start pose) and the direction of
        # north it assumed there; None for a stored calibration (its spot is unknown)
        self.mag_reference: tuple[float, float, float] | None = None
        self.bank = self._bank(cfg.initial_pose)
        self.drive_variant = DRIVE_VARIANT[cfg.role]
        self.fingerprints = fingerprints if fingerprints is not None else FingerprintMap(cfg.fingerprint)
        self.slam = Slam(cfg.slam) if cfg.role == "lead" else None
        # lead: its SLAM-fused reference against its GoT filter and its odometry, before a sample is mapped
        self.reference_check = ReferenceCheck(cfg.reference_check) if cfg.role == "lead" else None
        self.mag = MagCalibration.from_dict(cfg.magnetometer) if cfg.magnetometer else None
        self.state = READY if self.mag is not None else STARTING
        # the motors' field: their currents from ODOM and BATTERY, subtracted from every MAG sample once a
        # calibration holds the coupling (estimators.MOTOR_FIELD_COMPENSATION; None: off)
        self._currents = MotorCurrents(cfg.odometry.counts_per_rev) if estimators.MOTOR_FIELD_COMPENSATION else None
        self._spin = MagSpinCalibration(cfg.odometry, turn_rate=CAL_TURN_RATE,
                                        excite_s=CAL_EXCITE_S if self._currents is not None else 0.0)
        self._cal_hold: list[tuple[int, int, int]] = []
        self._cal_t0: float | None = None
        self._cycle_s = 0.08 * len(cfg.beacons) + 0.04
        self._last_fix_t = -math.inf
        self._last_scan_t = -math.inf
        # what the SLAM's match covariance (the one its pose is fused with) leaves out of its propagated one (m², map
        # frame): the drift along a direction its scans do not see, which every fused pose since shares; in the
        # reference's covariance only with fingerprint.reference_drift, in the range map's reference statistic always
        self._slam_drift = np.zeros((2, 2))
        self._origin = np.asarray(cfg.initial_pose, float)
        self._odo_acc = np.zeros(3)  # dt, v dt, w dt
        self._odo_cov = np.zeros((2, 2))
        self._mag_acc = [0, 0.0, 0.0, 0.0, 0.0]  # n, sum sin, sum cos, first t, sum t
        self._field_acc = [0, 0.0, 0.0, 0.0, 0.0]  # n, sum b_x, sum b_y, first t, sum t (body-frame field)
        self._dr_pose: np.ndarray | None = None  # dead-reckoned pose in the map frame (odom anchored at start)
        self._scan_points: np.ndarray | None = None  # latest revolution in base_link, for the safety stop
        self._wheel_twist: tuple[float, float, float] | None = None  # (t, v, w) of the last odometry step
        self.navigator = self._navigator(cfg)
        self.shared_occupancy: OccupancyMap | None = None  # the lead's map as received (client)
        self.drive = DiffDrive(0.5 * (cfg.odometry.wheel_radius_left + cfg.odometry.wheel_radius_right),
                               cfg.odometry.wheel_base)
        self.references = Track(self._track_rows)  # lead: the reference position of every fix it fingerprinted
        # lead, fingerprint.reference_optimised: every ping its range map took, in order, as (the SLAM scan its
        # reference was last fused with, the reference pose, the rest of `_sample_at`'s arguments), to re-place on
        # the optimised trajectory; None where it cannot (no SLAM, the option off, or a map loaded with cells from
        # before, which a rebuild from this run's pings would drop)
        self._mapped_pings: list[tuple] | None = (
            [] if self.slam is not None and cfg.fingerprint.reference_optimised and not self.range_map.cells else None)
        self.battery_v: float | None = None
        self.last_status: dict | None = None

    def _bank(self, pose) -> EstimatorBank:
        sx, sy, syaw = self.cfg.initial_sigma
        fusion = default_config(initial_state=(*pose, 0.0, 0.0),
                                initial_covariance=(sx * sx, sy * sy, syaw * syaw, 0.01, 0.01))
        cfg = self.cfg
        heading_var = fusion.sensors["magnetometer"].covariance[0]
        ranging = RangeFilterConfig(stated_sigma=cfg.range_sigma)

        def make(variant: str) -> RangeEstimator:
            assisted = RANGE_VARIANTS[variant]
            config = range_config(variant, ranging, cfg.odometry.wheel_base)
            est = RangeEstimator(cfg.beacons, cfg.receiver_z, cfg.receiver_xy, config, heading_var,
                                 self.range_map if assisted else None, self.magnetic_map if assisted else None,
                                 diagnostics=cfg.estimators == "compare")
            est.heading_reference = self.mag_reference
            return est
        return EstimatorBank(role_variants(cfg.role, cfg.estimators, cfg.fingerprint.reference), fusion, make,
                             track_rows=self._track_rows)

    @property
    def _track_rows(self) -> int | None:
        """A deployed robot runs for days: its tracks keep the newest rows; an experiment's keep the run."""
        return None if self.cfg.estimators == "compare" else DRIVE_TRACK_ROWS

    def init_position(self, x: float, y: float, yaw: float) -> None:
        """VDA 5050 initPosition: restart the estimators at this map pose (with the configured initial sigma)
        and re-anchor dead reckoning there. The lead cannot: its map frame is the SLAM map it is building."""
        if self.slam is not None:
            raise ValueError("the lead's map frame is its SLAM map; its pose cannot be reset")
        if not self.ready:
            raise ValueError("the magnetometer calibration is still running")
        pose = np.array([x, y, yaw], float)
        tracks = self.bank.tracks
        self.bank = self._bank(pose)
        self.bank.tracks = tracks
        if self._dr_pose is not None:  # origin ∘ odometry = pose, with the odometry accumulated so far
            odo = compose(inverse(self._origin), self._dr_pose)
            self._origin = compose(pose, inverse(odo))
            self._dr_pose = pose
        else:
            self._origin = pose
        self.navigator.cancel()

    @property
    def safety_stopped(self) -> bool:
        """The lidar safety stop is holding the robot (an obstacle inside the safety distance)."""
        return self.navigator.safety_stopped

    @staticmethod
    def _navigator(cfg: AgentConfig) -> Navigator:
        n = cfg.nav
        if n.controller == "go_to_point":
            controller = GoToPoint(n.max_speed, n.max_turn_rate, goal_tolerance=n.goal_tolerance)
        else:
            controller = PurePursuit(PurePursuitLimits(max_speed=n.max_speed, max_turn_rate=n.max_turn_rate,
                                                       goal_tolerance=n.goal_tolerance))
        # Plans keep the capped uncertainty margin wherever the map leaves room: in warehouse-long the clients'
        # stated covariance gave 0.1 m (2 sigma) while their true error reached 0.59 m at p95 (docs/navigation.md).
        # The lead plans on no map: it is unchanged.
        return Navigator(NavigatorConfig(robot_radius=n.robot_radius, safety_distance=n.safety_distance,
                                         mark_scan_obstacles=False,
                                         preferred_margin=NavigatorConfig.max_uncertainty_margin), controller)

    # ------------------------------------------------------------------ inputs
    def on_message(self, t: float, msg: Message) -> None:
        """One device message, measured at t (host seconds)."""
        f = msg.fields
        name = msg.name
        if name == "ODOM":
            if self._currents is not None:
                self._currents.odometry(t, f["left_counts"], f["right_counts"], (f["left_duty"], f["right_duty"]))
            self.on_odometry(t, f["left_counts"], f["right_counts"])
        elif name == "MAG":
            self.on_magnetometer(t, f["x"], f["y"], f["z"], f["flags"])
        elif name == "GOT":
            self.on_got(t, [(b["tx_id"], b["rssi"], b["time_us"]) for b in f["beacons"]])
        elif name == "BATTERY":
            self.battery_v = f["mv"]
            if self._currents is not None:
                self._currents.battery(f["mv"])
        elif name == "STATUS":
            self.last_status = f
        elif name == "HELLO":
            self.counters.board_resets += 1
            self.odometry.reset()
            self._spin.on_hello()
            if self._currents is not None:
                self._currents.reset()

    def on_odometry(self, t: float, left: int, right: int) -> None:
        if self.state == CALIBRATING:
            self._spin.add_odometry(t, left, right)
        step = self.odometry.update(t, left, right)
        if step is None:
            return
        self.counters.odom += 1
        self._wheel_twist = (step.t, step.v, step.w)
        self._dr_pose = compose(self._origin, (step.x, step.y, step.yaw))
        self.window.add_pose(t, *self._dr_pose)
        self._fuse_odometry(step)
        if self.slam is not None:
            self.slam.add_odometry(t, self._dr_pose)

    def _fuse_odometry(self, step) -> None:
        """Feed the filters one twist per FUSION_PERIOD: the mean of the steps since, with its covariance."""
        acc = self._odo_acc
        acc[0] += step.dt
        acc[1] += step.v * step.dt
        acc[2] += step.w * step.dt
        self._odo_cov += step.twist_cov * (step.dt * step.dt)
        if acc[0] < FUSION_PERIOD:
            return
        T = acc[0]
        self.bank.process(step.t - T / 2, "odometry", (acc[1] / T, acc[2] / T), self._odo_cov / (T * T))
        self.bank.range_odometry(step.t - T, step.t, acc[1] / T, acc[2] / T, self._odo_cov / (T * T))
        acc[:] = (0.0, 0.0, 0.0)
        self._odo_cov = np.zeros((2, 2))

    def _fuse_heading(self, t: float, yaw: float) -> None:
        """Circular mean of the headings of one FUSION_PERIOD, stamped at their mean time."""
        acc = self._mag_acc
        if acc[0] == 0:
            acc[3] = t
        acc[0] += 1
        acc[1] += math.sin(yaw)
        acc[2] += math.cos(yaw)
        acc[4] += t
        if t - acc[3] < FUSION_PERIOD:
            return
        self.bank.process(acc[4] / acc[0], "magnetometer", (math.atan2(acc[1], acc[2]),))
        self.bank.range_heading(acc[4] / acc[0], math.atan2(acc[1], acc[2]))
        acc[:] = (0, 0.0, 0.0, 0.0, 0.0)

    def on_magnetometer(self, t: float, x: int, y: int, z: int, flags: int) -> None:
        if flags:
            return  # overflow or read error: no heading from this sample
        self.counters.mag += 1
        currents = self._currents.currents if self._currents is not None else None
        if self.state != READY:
            self._calibration_sample(t, (x, y, z), currents)
            return
        yaw = self.mag.heading((x, y, z), currents)
        if yaw is not None:
            self._fuse_heading(t, yaw)
        body = self.mag.body_field((x, y, z), currents)
        if body is not None:
            self._fuse_field(t, body)

    def _fuse_field(self, t: float, body: tuple[float, float]) -> None:
        """Mean body-frame field of one FUSION_PERIOD, stamped at the mean time: to the estimators that hold the
        magnetic map and, on the lead, into that map against its reference heading."""
        acc = self._field_acc
        if acc[0] == 0:
            acc[3] = t
        acc[0] += 1
        acc[1] += body[0]
        acc[2] += body[1]
        acc[4] += t
        if t - acc[3] < FUSION_PERIOD:
            return
        n = acc[0]
        tm, bx, by = acc[4] / n, acc[1] / n, acc[2] / n
        acc[:] = (0, 0.0, 0.0, 0.0, 0.0)
        # the calibration's scatter, not divided by n: the motors' field and the soft-iron residual do not average
        var = self.mag.field_sigma() ** 2
        self.bank.range_field(tm, bx, by, var)
        if self.role != "lead":
            return
        if not self._reference_trusted(tm):
            return  # same rule as the range-error map
        at = self._reference_pose(tm)
        self.magnetic_map.add_field(tm, at.x, at.y, at.yaw, bx, by, var, at.cov[2, 2], at.cov[:2, :2])

    def _reference_trusted(self, t: float) -> bool:
        """Whether a sample taken at t may be mapped against the lead's reference: with the SLAM-fused reference, a
        scan at most REFERENCE_SCAN_AGE_S old and the reference check passed (`ReferenceCheck`)."""
        if self.fingerprints.config.reference != "fused_slam":
            return True
        if t - self._last_scan_t > REFERENCE_SCAN_AGE_S:
            return False
        if self.reference_check is not None and not self.reference_check.trusted(t):
            self.counters.reference_refused += 1
            return False
        return True

    def on_got(self, t: float, pings: list[tuple[int, int, int]]) -> None:
        """One GoT packet: (tx id, rssi, time of flight µs) per beacon heard."""
        self.counters.got_packets += 1
        for tx_id, rssi, time_us in pings:
            self.window.add_ping(t, tx_id, time_us, rssi)
            self._on_range(t - self.window.latency_s, tx_id, time_us)
        pending = self.window.pending(t)
        if pending < len(self.cfg.beacons) and not (pending >= 3 and t - self._last_fix_t >= self._cycle_s):
            return
        self._last_fix_t = t
        est = self.bank.pose(t, self.drive_variant)
        yaw_dr = self._dr_pose[2] if self._dr_pose is not None else est.yaw
        # The prediction settles the solver's discrete choices (mirror side, which beacon to drop), widened so
        # that an overconfident filter cannot lock in a wrong one.
        prior = (est.x, est.y, est.cov[:2, :2] + PRIOR_WIDEN)
        fix = self.solver.solve(t, self.window.collect(t, map_from_odom_yaw=est.yaw - yaw_dr), prior)
        if not fix:
            self.counters.fixes_refused[fix.reason] = self.counters.fixes_refused.get(fix.reason, 0) + 1
            return
        self.counters.fixes += 1
        self.bank.tracks["got_raw"].add(t, fix.x, fix.y)
        if self.role == "lead":
            # The reference is taken before this fix enters the filter, so the error is not measured against itself.
            at = self._reference_pose(t)
            self.references.add(t, at.x, at.y)
            if self.fingerprints.add_sample(t, (fix.x, fix.y), (at.x, at.y), at.cov[:2, :2]):
                self.counters.fingerprint_samples += 1
        else:
            # The patched filter's own estimate chooses among the fix's alternatives, so that baseline does not lean
            # on the tightly coupled filter; a robot that runs only its driving estimate uses that one.
            at = self.bank.pose(t, PATCH_PRIOR_VARIANT if PATCH_PRIOR_VARIANT in self.bank.filters
                                else self.drive_variant)
        patched = self.fingerprints.patch((fix.x, fix.y), fix.cov, prior_xy=(at.x, at.y))
        self.bank.process(t, "got", (fix.x, fix.y), fix.cov)
        if self.role == "client":
            self.bank.process(t, "got_patched", (patched.x, patched.y), patched.cov)
        self.bank.tracks["got_patched"].add(t, patched.x, patched.y)

    def _on_range(self, t: float, beacon_id: int, time_us: float) -> None:
        """One beacon's range, as it arrives: to the tightly coupled estimators and (lead) into the range-error
        map, measured against the SLAM-fused pose of the receiver (its offset and height included)."""
        if not (math.isfinite(time_us) and time_us > 0) or beacon_id not in self.cfg.beacons:
            return
        r = time_us * 1e-6 * self.window.speed_of_sound
        lo, hi = self.cfg.range_gate
        if not lo <= r <= hi:
            return
        var = self.cfg.range_sigma ** 2
        self.bank.range(t, beacon_id, r, var)
        if self.role != "lead" or not self.ready:
            return
        if not self._reference_trusted(t):
            return
        at, cov, shared = self._range_reference(t)
        if self._mapped_pings is not None:
            self._mapped_pings.append((self.slam.scans_processed - 1, (at.x, at.y, at.yaw), t, beacon_id, r, var, cov,
                                       shared))
        self.range_map.add(*self._sample_at((at.x, at.y, at.yaw), t, beacon_id, r, var, cov, shared))

    def _reference_pose(self, t: float):
        """The lead's reference pose at t, with the SLAM-fused reference's covariance widened by the SLAM's drift
        (`Slam.propagated_covariance` beyond its match covariance): the fusion takes each scan's pose as an
        independent measurement with the match covariance, so its own covariance misses a slide along an aisle
        that every scan shares."""
        at = self.bank.pose(t, REFERENCE_VARIANT[self.fingerprints.config.reference])
        if not self.fingerprints.config.reference_drift or not self._drift_applies():
            return at
        cov = np.array(at.cov, float)
        cov[:2, :2] += self._slam_drift
        return replace(at, cov=cov)

    def _drift_applies(self) -> bool:
        """Whether the reference is the SLAM-fused pose and its SLAM has reported a drift."""
        return self.fingerprints.config.reference == "fused_slam" and bool(self._slam_drift.any())

    def _range_reference(self, t: float):
        """The reference pose at t, its position covariance, and that covariance with the SLAM's drift (whether or
        not the reference's own covariance holds it, `FingerprintConfig.reference_drift`): the error a pass of
        pings shares, which the map's cells carry for a client's offset state."""
        at = self._reference_pose(t)
        shared = np.array(at.cov[:2, :2], float)
        if not self.fingerprints.config.reference_drift and self._drift_applies():
            shared += self._slam_drift
        return at, at.cov[:2, :2], shared

    def _sample_at(self, pose, t: float, beacon_id: int, r: float, var: float, cov, shared) -> tuple:
        """RangeErrorMap.add's arguments for a range taken at the reference pose (x, y, yaw): at the receiver's
        position (its offset and height included)."""
        x, y, yaw = pose
        b = self.cfg.beacons[beacon_id]
        ox, oy = self.cfg.receiver_xy
        c, s = math.cos(yaw), math.sin(yaw)
        return (str(beacon_id), t, x + c * ox - s * oy, y + s * ox + c * oy, b.x, b.y, r, var, cov,
                b.z - self.cfg.receiver_z, shared)

    def optimised_poses(self, scans, poses) -> np.ndarray:
        """Poses (n x 3, map frame) referenced to the SLAM's scans (indices into its trajectory) moved as their scan
        moved from its online pose to its pose on the optimised graph (a solve under way completed first):
        p' = T_opt ∘ T_online⁻¹ ∘ p. A pose whose scan moved by less than UNMOVED (the rounding of re-expressing a
        scan on its keyframe's node: the graph did not move it) stays as it was, to the bit."""
        scans = np.asarray(scans, int)
        poses = np.asarray(poses, float).reshape(-1, 3)
        online = self.slam.trajectory(corrected=False)[scans, 1:]
        opt = self.slam.trajectory(corrected=True)[scans, 1:]
        dx, dy = poses[:, 0] - online[:, 0], poses[:, 1] - online[:, 1]
        c, s = np.cos(online[:, 2]), np.sin(online[:, 2])
        rx, ry = c * dx + s * dy, -s * dx + c * dy  # the pose in its scan's frame
        c, s = np.cos(opt[:, 2]), np.sin(opt[:, 2])
        moved = np.column_stack([opt[:, 0] + c * rx - s * ry, opt[:, 1] + s * rx + c * ry,
                                 poses[:, 2] + (opt[:, 2] - online[:, 2])])
        same = np.all(np.abs(opt - online) <= UNMOVED, axis=1)
        moved[same] = poses[same]
        return moved

    def place_on_optimised_trajectory(self) -> int:
        """Lead, `FingerprintConfig.reference_optimised`: rebuild the range map's cells from every ping it took, in
        the order it took them, each at its reference moved with its scan onto the SLAM's optimised graph
        (`optimised_poses`). The same pings, the same weights, covariances and pose rule: only the places move.
        Returns the pings re-added (0: nothing to re-place)."""
        pings = self._mapped_pings
        if not pings:
            return 0
        moved = self.optimised_poses([p[0] for p in pings], [p[1] for p in pings])
        emap = self.range_map
        emap.clear_cells()
        for (_, _, *rest), pose in zip(pings, moved):
            emap.add(*self._sample_at(tuple(pose), *rest))
        return len(pings)

    def on_scan(self, t: float, scan) -> None:
        """One lidar revolution (angles, ranges, per-point times) ending at t (lead)."""
        if self.slam is None or self._dr_pose is None:
            return
        self.counters.scans += 1
        self._last_scan_t = t
        res = self.slam.process(t, scan, self._dr_pose)
        pose = res.pose
        self.bank.tracks["slam"].add(t, pose[0], pose[1], pose[2])
        self.bank.process(t, "slam", tuple(pose), res.covariance)
        if res.propagated_covariance is not None:  # else it stays 0
            w, v = np.linalg.eigh(res.propagated_covariance[:2, :2] - res.covariance[:2, :2])
            self._slam_drift = (v * np.maximum(w, 0.0)) @ v.T
        self._check_reference(t)
        ranges = np.asarray(scan.ranges, float)
        angles = np.asarray(scan.angles, float)
        ok = np.isfinite(ranges) & (ranges > 0.0)
        pts = np.column_stack([ranges[ok] * np.cos(angles[ok]), ranges[ok] * np.sin(angles[ok])])
        self._scan_points = transform_points(self.cfg.slam.laser_pose, pts)

    def _check_reference(self, t: float) -> None:
        """The SLAM-fused reference at this scan against the lead's range filters (which never see the SLAM) and
        against the wheel odometry's motion."""
        if self.reference_check is None or self.fingerprints.config.reference != "fused_slam":
            return
        started = [v for v in CHECK_VARIANTS if v in self.bank.ranging and self.bank.ranging[v].started]
        if not started or not self.ready:
            return
        ref = self._reference_pose(t)
        independent = [self.bank.pose(t, v) for v in started]
        self.reference_check.update(t, (ref.x, ref.y, ref.yaw), ref.cov[:2, :2],
                                    [((p.x, p.y), p.cov[:2, :2]) for p in independent], self._dr_pose)

    # ------------------------------------------------------------------ calibration
    def _calibration_sample(self, t: float, raw: tuple[int, int, int],
                            currents: tuple[float, float] | None) -> None:
        if self._cal_t0 is None:
            self._cal_t0 = t
        if self.state == STARTING:
            self._cal_hold.append(raw)
        else:
            self._spin.add_mag(t, *raw, currents=currents)

    def _calibration_command(self, t: float) -> tuple[float, float]:
        """Hold still (heading reference), then the spin procedure; wheel speed targets (rad/s)."""
        if self.state == STARTING:
            if self._cal_t0 is None or t - self._cal_t0 < CAL_HOLD_S:
                return 0.0, 0.0
            self.state = CALIBRATING
        left, right = self._spin.command(t)
        if self._spin.state != SPINNING:
            self._finish_calibration()
        return left, right

    def _finish_calibration(self) -> None:
        """The spin's ellipse fit; the start pose's known yaw fixes the mounting offset (heading reference)."""
        self.state = READY
        try:
            cal = self._spin.result()
        except MagCalibrationError as e:
            log.error("%s: magnetometer calibration failed (%s); heading from odometry only", self.cfg.robot_id, e)
            return
        headings = [h for h in (cal.heading(s) for s in self._cal_hold) if h is not None]
        if headings:
            mean = math.atan2(sum(math.sin(h) for h in headings), sum(math.cos(h) for h in headings))
            cal.mounting_yaw += mean - self.cfg.initial_pose[2]
            x0, y0 = self.cfg.initial_pose[0], self.cfg.initial_pose[1]
            self.mag_reference = (x0, y0, cal.north_yaw - cal.declination)
            for est in self.bank.ranging.values():
                est.heading_reference = self.mag_reference
        self.mag = cal
        q = cal.quality
        log.info("%s: magnetometer calibrated: %d samples, radius %.3f G, rms %.4f", self.cfg.robot_id,
                 q.samples_used, q.radius_gauss, q.radius_rms)
        if self._spin.motor_field_fit is not None:
            k = self._spin.motor_field_fit
            log.info("%s: motors' field identified on %d samples: %s G per stall current, residual %.4f G",
                     self.cfg.robot_id, k.samples, np.round(k.coupling, 4).tolist(), k.residual_rms)
        elif self._spin.failure:
            log.warning("%s: %s", self.cfg.robot_id, self._spin.failure)

    # ------------------------------------------------------------------ outputs
    @property
    def ready(self) -> bool:
        return self.state == READY

    @property
    def odom_pose(self) -> np.ndarray | None:
        """The dead-reckoned pose (odometry anchored at the start pose); None before the first odometry step."""
        return self._dr_pose

    def set_goals(self, nodes) -> None:
        """Drive through the (x, y) nodes; an empty route means stand still, done at once."""
        nodes = list(nodes)
        if nodes:
            self.navigator.set_goals(nodes)
        else:
            self.navigator.hold()

    def occupancy_map(self) -> OccupancyMap | None:
        """Lead: its SLAM map so far, thresholded as map_server does (what it shares); None before its first scan."""
        if self.slam is None or not self.slam.keyframes:
            return None
        grid = self.slam.grid
        return OccupancyMap.from_probability(grid.probability(), grid.resolution,
                                             (float(grid.origin[0]), float(grid.origin[1])))

    def use_map(self, occupancy: OccupancyMap, refit: bool = True) -> None:
        """Client: plan on the lead's shared map (a route under way is replanned), and take the detour over or
        around its obstacles as the range-error map's physical mean (ranging.detour_mean), its prior refitted now
        (`refit`; False: the caller has the replica refit it in the background). The lead steers by its lidar
        and its own SLAM, not by a copy of its map."""
        if self.slam is not None:
            raise ValueError("the lead builds the map; it does not plan on a shared copy")
        self.shared_occupancy = occupancy
        self.navigator.set_map(occupancy)
        beacons = {str(k): (b.x, b.y, b.z) for k, b in self.cfg.beacons.items()}
        previous = self.range_map.prior_mean  # its paths are taken over where this version left them unchanged
        detour = DetourMean(occupancy, beacons, self.cfg.receiver_z, self.range_map.config.cell,
                            previous=previous if isinstance(previous, DetourMean) else None,
                            per_obstacle=self.cfg.fingerprint.detour_per_obstacle,
                            amplitudes=OPEN_AMPLITUDES if self.cfg.fingerprint.detour_open_amplitudes else AMPLITUDES)
        self.range_map.use_physical_mean(detour, refit=refit)

    def pose(self, t: float):
        """The estimate this robot steers by and reports."""
        return self.bank.pose(t, self.drive_variant)

    def control(self, t: float) -> WheelCommand:
        """Wheel speeds for now: the calibration spin, then the navigator on the driving estimate."""
        if self.state != READY:
            left, right = self._calibration_command(t)
        else:
            p = self.pose(t)
            self.navigator.position_cov = np.asarray(p.cov, float)[:2, :2]  # plans keep a margin for it
            twist = self._wheel_twist
            odom = twist[1:] if twist is not None and t - twist[0] <= ODOM_FRESH_S else None
            left, right = self.drive.wheel_speeds(*self.navigator.update(t, (p.x, p.y, p.yaw), self._scan_points,
                                                                         odom))
            if self.navigator.stalled_forward and self.cfg.nav.contact_update:
                self._contact(t)
        return WheelCommand(left, right, self.cfg.cmd_timeout_s)

    def _contact(self, t: float) -> None:
        """The wheels stalled while driving forward: a contact measurement to the estimate steered by, if it is the
        filter with the lead's maps and the lead's map is here (the unassisted baselines never see it)."""
        est = self.bank.ranging.get(self.drive_variant)
        if est is None or not RANGE_VARIANTS[self.drive_variant] or self.shared_occupancy is None:
            return
        got = est.contact(t, self.shared_occupancy, self.cfg.nav.robot_radius, CONTACT_REACH,
                          self.cfg.nav.contact_heading_reanchor)
        if got is None:
            log.info("%s: stalled at %.1f s, no obstacle of the map within %.1f m in front: estimate unchanged",
                     self.cfg.robot_id, t, CONTACT_REACH)
            return
        if got.ambiguous:
            log.info("%s: stalled at %.1f s, obstacles on both sides nearly as likely: estimate unchanged",
                     self.cfg.robot_id, t)
            return
        log.info("%s: stalled at %.1f s against (%.2f, %.2f): estimate (%.2f, %.2f) -> (%.2f, %.2f), variance x%.1f",
                 self.cfg.robot_id, t, *got.contact.point, *got.before[:2], *got.after[:2], got.scale)

    def record(self, t: float) -> None:
        self.bank.record(t)
