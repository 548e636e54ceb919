"""Online 2-D SLAM: de-skewed scan-to-map matching, keyframes, submap loop closure on a pose graph."""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np

from assistloc_host.slam.geometry import compose, relative, transform_points, wrap
from assistloc_host.slam.grid import OccupancyGrid, incidence_sin
from assistloc_host.slam.loop_search import branch_and_bound_search, window_poses
from assistloc_host.slam.matcher import (MatchResult, MatcherConfig, ScanMatcher, correlative_search,
                                         correlative_volume, gauss_newton, mahalanobis2, margin_across,
                                         scan_information, score_overlap)
from assistloc_host.slam.place_recognition import PlaceRecognition, PlaceRecognitionConfig, window_probabilities
from assistloc_host.slam.pose_graph import PoseGraph, edge_covariance
from assistloc_host.slam.scan import OdometryBuffer, Scan, scan_points, scan_time, surface_normals
from assistloc_host.slam.scan_icp import IcpConfig, point_to_line_icp
from assistloc_host.slam.verification import (Verification, disagreeing_passes, held_disagreement, lone_closures,
                                              return_pairs, standing_rejections, unverified_revisits,
                                              with_lone_closures, with_reached, with_returns)


# A far wall seen at grazing incidence: an A1's hits 0.27-0.47 m apart between 4 and 6 m on a wall 1.25 m off
# (tests/test_slam_aisle_slide.py); a line fit spans them.
NORMAL_MAX_GAP = 0.5
# A line fit's rms residual from range noise alone is below one range sigma (five points, noise along the beams); a
# corner or clutter in the five leaves more.
NORMAL_TOLERANCE = 2.0
CHI2_3_999 = 16.266  # the chi-square distribution's 99.9 % quantile at 3 degrees of freedom (x, y, yaw)
# Keyframes per map of SlamConfig.final_submap_nodes: the count of the final refinement measured before it ((b')
# of docs/slam.md's "Scan-only chain edges, a final refinement, the recent-keyframe map per scan").
FINAL_MAP_KEYFRAMES = 40
# The graph's covariances are tighter than the edges' real errors: against the reference's keyframe poses the
# closures' and match edges' median chi2 is 2.5-5.6 times chi2(3)'s 2.37 (docs/slam.md, "Closure and chain
# covariances against their residuals"); a map node's ties take the graph's relative covariance times this
# (measured x0.25 / x1 / x4 / x9 / x16: docs/slam.md, "A final refinement against map nodes of their own").
DRAWING_VARIANCE_FACTOR = 4.0


@dataclass
class SlamConfig:
    resolution: float = 0.05
    levels: int = 3  # matching resolutions: 0.05, 0.1, 0.2 m
    min_range: float = 0.15
    max_range: float = 12.0
    laser_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)  # laser in base_link
    # Far hits are sparse dots on walls seen at grazing incidence; mapping them makes fake along-wall structure.
    map_max_range: float = 6.0
    # Matching uses points this far at most: they land inside the area the last map update covered, so the edge of the
    # mapped area (where a wall seems to end) cannot pull the estimate backwards.
    match_max_range: float = 5.0
    # ... unless fewer points lie there: then the nearest this many are matched, farther ones included. In an open hall
    # (walls 5-15 m off) the 5 m cap left a third of a SICK scan, a few dozen points: too few to hold the heading or to
    # verify a loop closure (docs/slam.md, "More Radish logs"). A scan with this many points near is matched as before.
    match_min_points: int = 150
    # Range noise of the sensor (1 sigma): range_sigma_const + range_sigma_rel * r. Defaults: the RPLidar A1 as the
    # simulator models it (2 mm + 0.5 %; datasheet: resolution < 1 % of the distance); CARMEN logs (SICK LMS) declare
    # their own (carmen.carmen_config).
    range_sigma_const: float = 0.002
    range_sigma_rel: float = 0.005
    # A hit is mapped only if its expected error across the surface it hit (the range noise and the keyframe's yaw
    # uncertainty levered by the range, each projected on the surface normal: Slam.normal_sigma) is at most this many
    # cells; beyond a cell it would mark a cell next to the wall's own. map_max_range caps it where a sensor's noise
    # model does not hold (the A1: see docs/slam.md, "Far points from the noise model").
    map_max_sigma_cells: float = 1.0
    # Consecutive hits of a scan closer than this lie on one surface and are joined in the map (grid._surface_fill).
    # A far wall seen at grazing incidence is a row of dots farther apart (an A1 at 1 deg steps, a wall 1.25 m to the
    # side: 0.35 m apart at 5 m), and a scan matched to the previous keyframe's dots is pulled back to where that
    # keyframe saw them: along a bare corridor with exact odometry the pose lags 0.41-0.77 m over 20 m; joined to
    # 0.5 m, 0.01-0.03 m (docs/localization.md, "The lead's reference along the aisles"). Measured mixed at 0.5 m, so
    # 0.25 m stays.
    surface_max_gap: float = 0.25
    # Optional (None: off, main's): hits farther apart than that are joined too, up to this, where they lie on one
    # continuous surface: four consecutive beams on one line within the range noise (grid._on_one_surface), so the
    # gap is one beam step's at that range and incidence; not across an occluding edge or an opening the beams saw
    # through (on the simulated lead routes 0-0.3 % of its joins leave the walls, a fixed 0.5 m join's 2-19 %).
    # Measured at 0.5 m: the warehouse bench 0.056 / 0.037 / 0.075 -> 0.033 / 0.032 / 0.035 m, but most Radish logs
    # worse (freiburg-079 0.059 -> 0.082 m) and thesis-maze seed 2's client 0.031 -> 0.044 m (docs/slam.md, "Far
    # surfaces joined by continuity"): off.
    surface_follow_gap: float | None = None
    # Each occupied cell keeps the mean position of its hits, and the matching fields measure the distance to that
    # point instead of the cell's centre, sampled by interpolating the offset to it (grid._stamp_surface,
    # LikelihoodField._surface_value): a wall is placed where it is, not on the 5 cm lattice (docs/slam.md,
    # "Surfaces placed within their cell").
    subcell_surfaces: bool = False
    # The robot's matching map's coarse levels from the fine cells instead of the max-pooled occupancy, which moves a
    # wall onto the coarse lattice: "offsets" (the only mode), the fine cells' centres as sub-cell surface points
    # (grid._stamp_surface). The finest level and the loop search's submaps as they are (docs/slam.md, "Coarse levels
    # without the lattice bias").
    coarse_fine_field: str | None = None
    rebuild_radius: float = 5.0  # a rebuilt matching map takes the keyframes within this distance of the robot (m)
    update_distance: float = 0.2  # map update + keyframe after this much motion (m)
    update_yaw: float = 0.15  # (rad)
    max_match_points: int = 500  # denser scans are strided down for matching (the map still gets all)
    matcher: MatcherConfig = field(default_factory=MatcherConfig)
    # Odometry increment covariance (motion model of Thrun et al., Probabilistic Robotics 5.4): a per-step floor plus
    # a share of the distance driven and of the angle turned; wheel odometry errs by a few percent of both (the
    # degraded bench odometry: 2 % scale, 1-2 % noise; the thesis robot's encoders similar). The floor is what a step
    # errs by beyond that share: the bench odometry's 2 mm and 0.005 rad of noise plus 0.3 deg of heading bias per
    # step (0.010 rad); encoder quantisation (1,920 counts per wheel turn) is far below. It is both the matcher's prior
    # and the gate's: a floor several times the odometry's real error (the matcher prior's 5 cm / 0.05 rad it had
    # before) let a scan slide 0.2 m to a wrongly fitting place and the chain edge keep the slide.
    odom_trans_frac: float = 0.05
    odom_rot_frac: float = 0.05
    odom_sigma_xy: float = 0.01
    odom_sigma_yaw: float = 0.01
    # Optional (None: off, the floor above on both axes): the floor along the step's own direction. A heading error
    # moves a step sideways, not along itself, so along it the floor is the noise's 2 mm. The isotropic 1 cm, taken
    # at every scan (5.5 Hz, 4.5 cm steps at 0.25 m/s), lets a match move 1 cm a scan along a direction its scan
    # barely sees (and follow the pull of surface_max_gap's dots): along a bare 20 m corridor with exact odometry the
    # pose slides 0.41-0.77 m, with this at 2 mm 0.025-0.062 m (docs/localization.md, "The lead's reference along
    # the aisles"). Measured mixed (the warehouse lead's reference 0.146 -> 0.060 m on seed 2; freiburg-079
    # 0.059 -> 0.097 m, the maze bench's seed 3 0.020 -> 0.039 m): off.
    odom_sigma_along: float | None = None
    # Odometry heading bias per moving step (a wheel base or wheel size error: the same each step at a steady speed),
    # estimated online as the running mean of the matches' yaw innovations over about this many moving steps and
    # taken out of the prediction: with the tight prior above a bias left in would pull every match towards it.
    odom_bias_steps: int = 50
    # A direction of the position is observed by a scan (Slam._observe, the propagated covariance) where the scan
    # alone places the pose to within this (1 sigma): half a map cell. The weakest direction's scan sigma: thesis-
    # maze lead route median 0.015 m (95 % 0.029 m); warehouse-long's aisles median 0.051 m (5 % 0.029 m); elsewhere
    # in the warehouse 0.011 m (bench/slam_warehouse.py's runs, lidar seeds 1 and 3; docs/localization.md).
    observed_sigma: float = 0.025
    loop_closure: bool = True
    submap_keyframes: int = 10  # consecutive keyframes per loop-closure submap
    loop_every: int = 3  # try place recognition every n keyframes
    loop_min_gap: int = 40  # a submap must end this many keyframes before the current one
    # Submaps whose centre is within this distance of the estimate are candidates (m), or within the scan's reach (the
    # median range of its match points) where that is farther: in an open hall a scan sees a place from 6-10 m off.
    # Where the fixed search (these candidates, the window below) finds no verified closure, a second stage tries
    # farther ones too where the uncertainty of the estimate relative to the submap (the graph's path covariance,
    # PoseGraph.path_covariances) leaves their centre within that reach (Mahalanobis, the matcher's gate_chi2).
    loop_radius: float = 4.0
    # The first stage (and the prefetch ahead of it) admits a submap where one of its keyframes is within that reach,
    # in place of its centre: that keyframe was taken where the scan now sees, however far a long or curved submap's
    # mean lies (orebro seed 1: the return to the start never tried, submap 0's centre 4.6-5.7 m off, its keyframes
    # nearer). Still ranked by centre: by nearest keyframe, a long submap's tail took the place of the submap the robot
    # was in (acapulco seed 11; docs/slam.md, "The first stage by a submap's keyframes").
    loop_candidate_nearest: bool = False
    loop_window_xy: float = 1.5  # correlative search half-width around the estimate (m)
    loop_window_yaw: float = 0.2  # (rad)
    # The second stage's window: as far as that uncertainty reaches (the gate's sqrt(gate_chi2) sigma), where that
    # is beyond the fixed window and within this (m, rad); searched by branch and bound (loop_search.py), its
    # verification stricter, its correction beyond the fixed window.
    loop_window_max_xy: float = 5.0
    loop_window_max_yaw: float = 0.5
    # Third stage, where neither finds anything and the uncertainty exceeds that window: global place recognition
    # (place_recognition.py).
    place: PlaceRecognitionConfig = field(default_factory=PlaceRecognitionConfig)
    # The verification also asks whether the loop search ever was likely to find a pair that may overlap, not only
    # whether the final graph's uncertainty would let it: where that uncertainty is beyond the fixed window, a pair
    # counts as checked only where at one of the later keyframe's loop attempts the largest window more likely held
    # its pose relative to the earlier submap than missed it (_window_probability of the path covariance of that
    # moment at least one half), or a closure joins the two submaps; else it is unverified (a revisit passed while
    # the estimate was metres off, made certain later by closures elsewhere: freiburg-campus; docs/slam.md,
    # "freiburg-campus's wrong map"). Only the verdict changes. Off: at seed 11, not used for its bounds, it flagged a
    # right map (freiburg-campus: the pass was unreachable, later closures set it right).
    verify_reached: bool = False
    # The verification also re-matches, once at the end, each keyframe that came back along an earlier pass sooner
    # than the loop search looks (a submap ending within loop_min_gap keyframes of it, the chain's path from that
    # submap at least loop_min_gap * update_distance, its centre within the scan's reach: never tried), in the
    # submap around the final graph's relative pose, and holds the match against the graph across its strong axis
    # and in yaw (slam/verification.py: return_pairs, held_disagreement). Three consecutive keyframes each above
    # chi2(2)'s 99 % quantile and off by the truth label's 1.0 m (a point 5 m ahead) leave the map unverified
    # (aces seed 11: a corridor walked out and back within 40 keyframes, the return 4.3 degrees off; docs/slam.md,
    # "A pass that came back sooner than the loop search looks"). Only the verdict changes. On: no false alarm on
    # 78 validation runs, two seeds of them (1, 2) held out after its rule was set; one wrong map more flagged.
    verify_returns: bool = True
    # verify_reached's pairs judged as verify_returns judges a return, in place of flagged unseen: each keyframe of
    # an unreached pair's later submap is matched, once at the end, in the earlier submap around the final graph's
    # relative pose (Slam._held_match) and held against the graph across the match's strong axis and in yaw; the map
    # is unverified only where three consecutive keyframes disagree (chi2(2) 99 % and the truth label's 1.0 m at a
    # point 5 m ahead). A pair whose keyframes the match refuses (score, overlap, margins) stays unchecked and does
    # not flag; verification().unreached names every unreached pair. Records the loop attempts as verify_reached
    # does; with verify_reached on too, every unreached pair flags as before. Only the verdict changes. On: over the
    # validation set at seeds 7, 3, 11, 5, 1 and 2 (78 runs) it flags one wrong map more (freiburg-campus s3) and no
    # right map; verify_reached alone flagged freiburg-campus s11, a right map (docs/slam.md, "verify_reached's
    # pairs re-matched at the end").
    verify_reached_rematch: bool = True
    loop_min_score: float = 0.6
    loop_min_overlap: float = 0.5  # at least half the scan must land in the submap's known space
    loop_min_margin: float = 0.03  # best minus runner-up correlative score (mean per point) below this rejects
    loop_max_sigma: float = 0.03  # reject a match whose translation is less certain than this (m)
    loop_agreement: float = 0.2  # candidates of one attempt must put the robot within this of each other (m)
    # A closure the robust back end weights below this DCS scale counts as rejected (disagrees with the graph).
    loop_reject_scale: float = 0.5
    loop_recent: int = 50  # keyframes after a closure during which ...
    loop_recent_max_correction: float = 0.3  # ... the search window reaches only this far beyond 0.2 m (m)
    # The second stage also searches where the gate's reach exceeds the largest window but that window likely holds
    # the true pose (_window_probability at least one half, the bound _vouched holds a first-stage match to), not
    # only where it holds the reach (sigma up to 1.24 m): its best must still stand out by the largest window's
    # margin and pass the path covariance's gate. Off: on aces and infinite-corridor at seed 7 with
    # prediction_keep_pyramid the returns came back 3.2-3.5 m off at sigma 2.7-2.9 m (the largest window's
    # probability 0.77-0.82), outside the fixed window and searched nowhere else, and stayed open (docs/slam.md,
    # "Why more accurate sequential steps lose closures").
    loop_likely_windows: bool = False
    # With loop_likely_windows: a second-stage match found in a window that does not hold the gate's reach (searched
    # only because it likely holds the true pose) and in one submap only is held for a second recognition, in
    # another submap, that agrees (PlaceRecognition.corroborate), as _vouched holds a first-stage match whose window
    # likely misses the truth: not accepted alone. Matches in two submaps at the attempt agree: kept. Off: with
    # offsets and prediction_keep_pyramid orebro s3 closed a look-alike 3.8 m off from the +-5 m window (margins
    # 0.081 / 0.080 against 0.034), a wrong map not flagged (docs/slam.md, "Closures from a window that only likely
    # holds the truth, held for a second recognition").
    loop_likely_corroborate: bool = False
    # Floor added to measured edge covariances: a tenth of a map cell, and the yaw it makes over 5 m.
    edge_sigma_xy: float = 0.005
    edge_sigma_yaw: float = 0.001
    rebuild_tolerance: float = 0.02  # rebuild the map when optimisation moves a keyframe by more (m)
    # Work per scan while a closure's pose-graph update is under way, so no scan nears 100 ms: a sparse
    # Gauss-Newton step costs about 6 us CPU per node plus 8 us per edge here (the sparse solve and the
    # linearisation), a scan takes max(1, solve_work_per_scan // (nodes + edges)) of them; then the new matching map
    # is built, so many keyframes a scan. 6,600 is the 3,000 steps per keyframe of the graph without odometry edges
    # (about 1.2 edges per node) in these units, so a solve takes as much CPU a scan as it did there.
    solve_work_per_scan: int = 6600
    # Keyframes integrated into the new matching map per scan, on average: a rebuild of N keyframes takes
    # ceil(N / this) scans, its keyframes split among them in order by their cost (Slam._rebuild_shares).
    rebuild_keyframes_per_scan: int = 30
    # A keyframe's integration costs its overhead plus its mapped rays' summed length; the overhead costs as much
    # as this many metres of rays: on freiburg-079 0.27 ms a keyframe plus 1.15 us a metre of mapped ray (least
    # squares over 1,241 rebuild shares; docs/slam.md).
    rebuild_keyframe_cost_m: float = 230.0
    # A second measurement of each keyframe step that goes through no map: the new keyframe's scan aligned to the
    # previous keyframe's own scan by point-to-line ICP (scan_icp.py), from the odometry since then. Where the match
    # against the map disagrees with it (chi-square gate, both covariances) and it is the nearer to the odometry, the
    # match is the odd one of three and the chain edge takes the ICP's pose. Off: it helps intel's mean ATE and
    # relative error and hurts other logs (docs/slam.md, "Chain edges checked by scan-to-keyframe ICP").
    keyframe_icp: bool = False
    icp: IcpConfig = field(default_factory=IcpConfig)
    # Optional (None: off): a scan's share of a rebuild costs at most about this (in the same metres; 1.15 us each
    # on freiburg-079, so 60,000 m is about 70 ms): a rebuild whose keyframes cost more than its count of scans
    # allows takes more scans, so the new map is applied later (results change: docs/slam.md).
    rebuild_share_budget_m: float | None = None
    # A submap is built ahead for the attempt after a rebuild (Slam._prefetch_solved) only if its keyframes cost
    # more than this (same metres: about 17 ms on freiburg-079): cheaper ones, two in an attempt stay far from
    # 100 ms, and building one on a light scan would only raise the median scan (intel: +0.85 ms).
    solved_prefetch_min_m: float = 15000.0
    # Optional (None: off): a rebuilt matching map is matched in only where the last keyframe's own scan, matched in
    # it from the keyframe's solved pose, lands within this of that pose (m); else the graph is not reconciled
    # around the robot (the map drawn from older passes the solve left off the recent chain) and the scans keep
    # matching in the map they matched in, carried along by the last keyframe's move, with the keyframes added
    # since, until a later rebuild passes (docs/slam.md, "The matching map after a rebuild").
    rebuild_check_offset: float | None = None
    # Each scan point's map gradient taken across its own surface only (n nᵀ∇M, matcher.gauss_newton), where the scan's
    # neighbours in beam order give it a line (scan.surface_normals: steps up to NORMAL_MAX_GAP, rms off the line
    # within NORMAL_TOLERANCE range sigmas): a far wall mapped as a row of dots then holds the pose across itself but
    # no longer pulls it along to the last keyframe's dots. The scan-to-map match and its information only; loop
    # closures match as before (docs/slam.md, "The map's gradient across each point's surface").
    normal_gradient: bool = False
    # Once, after the last scan (and refine_closures, where asked for; Slam.refine_final_submaps, called by
    # commands/slam.run_log): the keyframes in groups of submap_keyframes consecutive ones; per group a map of the
    # FINAL_MAP_KEYFRAMES keyframes of other passes (at least loop_min_gap from every keyframe of the group) nearest
    # its centre within rebuild_radius, at their solved poses, that is a pose-graph node of its own, tied to each of
    # its keyframes by an edge as uncertain as the graph places that keyframe relative to the map's others (so the
    # map's frame is set by all of them, not by one); each group keyframe's scan matched in it (Gauss-Newton from its
    # solved pose, the loop checks) adds a robust (DCS) edge from the map's node; then one more solve. The map nodes
    # stay out of the trajectory and the map. Measured mixed: intel and freiburg-079 mean ATE better (0.0742 ->
    # 0.0734, 0.0663 -> 0.0642 m), seed 11 worse on both, on the validation set 5 of 13 logs worse and a right map
    # newly flagged (docs/slam.md, "A final refinement against map nodes of their own"): off.
    final_submap_nodes: bool = False

    def __post_init__(self) -> None:
        if self.coarse_fine_field not in (None, "offsets"):
            raise ValueError(f"coarse_fine_field must be \"offsets\" or unset, not {self.coarse_fine_field!r}")
        if self.loop_likely_corroborate and not self.loop_likely_windows:
            raise ValueError("loop_likely_corroborate holds the matches loop_likely_windows admits: it needs "
                             "loop_likely_windows = true")
        if self.coarse_fine_field and self.subcell_surfaces:
            raise ValueError("coarse_fine_field and subcell_surfaces: choose one (sub-cell surfaces place every "
                             "level's walls)")


@dataclass
class SlamResult:
    t: float
    pose: np.ndarray
    covariance: np.ndarray
    score: float
    fallback: bool
    map_updated: bool
    loop_closed: bool
    # The pose's covariance in the map frame, propagated (Slam.propagated_covariance); None where `covariance` is
    # already that (a localizer against a fixed map).
    propagated_covariance: np.ndarray | None = None


def _surface_follow(cfg: SlamConfig) -> dict:
    """The grid's arguments for SlamConfig.surface_follow_gap (the bound and the sensor's range noise) and
    SlamConfig.subcell_surfaces."""
    return {"surface_follow_gap": cfg.surface_follow_gap,
            "range_sigma": (cfg.range_sigma_const, cfg.range_sigma_rel), "subcell": cfg.subcell_surfaces}


@dataclass
class Keyframe:
    t: float
    points: np.ndarray  # base frame, de-skewed
    sensor: np.ndarray  # laser position in the base frame
    yaw_sigma: float = 0.0  # the keyframe's yaw uncertainty (1 sigma) from its match (rad)
    mapped: np.ndarray | None = None  # per point: goes into the map (Slam.mapped_hits)
    ray_length: float = 0.0  # the mapped hits' summed range (m): what integrating the keyframe costs


def supporting_keyframe(scan_xy: np.ndarray, hits: list[np.ndarray], cell: float) -> int:
    """Index of the hit set that shares the most cells (of size `cell`) with the scan's points: the keyframe of a
    submap whose part of the map the scan was matched against."""
    def keys(xy: np.ndarray) -> np.ndarray:
        c = np.floor(xy / cell).astype(np.int64)
        return c[:, 0] * (1 << 32) + c[:, 1]

    # Which sets hold each distinct cell, then a lookup per scan point: one sort instead of one np.isin per set.
    cells, at = np.unique(keys(np.concatenate(hits)), return_inverse=True)
    if not len(cells):
        return 0
    holds = np.zeros((len(cells), len(hits)), bool)
    holds[at, np.repeat(np.arange(len(hits)), [len(h) for h in hits])] = True
    scan = keys(scan_xy)
    pos = np.minimum(np.searchsorted(cells, scan), len(cells) - 1)
    return int(np.argmax(holds[pos[cells[pos] == scan]].sum(axis=0)))


def drawing_covariances(pairs: np.ndarray) -> np.ndarray:
    """Covariance of each of k poses relative to their mean, from the covariance pairs[a, b] of pose b relative to
    pose a (k x k x 3 x 3): with D_ab = X_b - X_a, X_m - X̄ is the mean over a of D_am, and by polarisation
    Cov(D_am, D_bm) = (P_am + P_bm - P_ab) / 2, so C_m = mean_a P_am - mean_ab P_ab / 2 (first order; the yaw's lever
    is in each P); the negative eigenvalues rounding leaves are set to 0."""
    c = pairs.mean(axis=0) - 0.5 * pairs.mean(axis=(0, 1))
    val, vec = np.linalg.eigh(0.5 * (c + c.transpose(0, 2, 1)))
    return (vec * np.maximum(val, 0.0)[:, None, :]) @ vec.transpose(0, 2, 1)


def balanced_runs(cost: np.ndarray, parts: int, last: float = 0.0) -> list[int]:
    """Lengths of `parts` consecutive non-empty runs of the items of `cost` (in order; 1 <= parts <= len(cost))
    whose largest run cost, the last run's counted with `last` more, is least (to 1e-6 of it): bisection on that
    cost, the runs but the last filled greedily up to it, an item left for each run after (which leaves the last
    run the least it can be)."""
    cost = np.asarray(cost, float)
    cum = np.r_[0.0, np.cumsum(cost)]

    def fill(cap: float) -> list[int]:  # the runs' ends, or [] if the last run would cost more than cap
        ends = [0]
        for i in range(parts - 1):  # as far as cap allows, leaving an item for each run after
            end = int(np.searchsorted(cum, cum[ends[-1]] + cap, side="right")) - 1
            ends.append(max(ends[-1] + 1, min(end, len(cost) - (parts - 1 - i))))
        return ends[1:] + [len(cost)] if cum[-1] - cum[ends[-1]] + last <= cap else []

    lo, hi = max(cost.max(), (cum[-1] + last) / parts), cum[-1] + last
    while hi - lo > 1e-6 * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if fill(mid) else (mid, hi)
    return [int(r) for r in np.diff(np.r_[0, fill(hi)])]


class Slam:
    """Feed `process(t, scan, odom_pose)` once per revolution; optionally `add_odometry(t, pose)` in between for a
    finer de-skew. The map frame coincides with the odometry frame at the first scan (which gets its odometry pose)."""

    def __init__(self, config: SlamConfig | None = None) -> None:
        self.config = cfg = config or SlamConfig()
        # grows to the building: growths move views
        self._grid = OccupancyGrid(cfg.resolution, room=True, surface_max_gap=cfg.surface_max_gap,
                                   coarse_fine_field=cfg.coarse_fine_field, **_surface_follow(cfg))
        self._pending: list[int] = []  # keyframes not yet in the rebuilt grid, in time order
        # A closure's pose-graph update under way: None, [] while solving, then [new grid, keyframes to go, its set]
        self._update: list | None = None
        self.matcher = ScanMatcher(cfg.matcher)
        self.odometry = OdometryBuffer()
        self.graph = PoseGraph()
        self.keyframes: list[Keyframe] = []
        self.pose: np.ndarray | None = None
        self.covariance = np.zeros((3, 3))
        # The pose's covariance in the map frame, propagated (odometry) and kept by the scans where they see
        # (Slam._observe); the one each keyframe had when inserted
        self.propagated_covariance = np.zeros((3, 3))
        self._kf_propagated: list[np.ndarray] = []
        self._kf_arrays: tuple | None = None  # (solves applied, keyframe positions, traces): _keyframe_positions
        self._last_odom: np.ndarray | None = None
        self._scan_refs: list[tuple[float, int, np.ndarray]] = []  # (t, keyframe, pose relative to it)
        self._online: list[tuple[float, np.ndarray]] = []
        # submap -> (graph version, fields, keyframe poses in its frame, the nodes it was built on if prefetched)
        self._submap_cache: dict[int, tuple[int, object, list, np.ndarray | None]] = {}
        # submap -> (the solved nodes it was built on, fields, keyframe poses): built on the scan a solve ends, for
        # the first attempt after the map rebuild it brings (_prefetch_solved)
        self._solved_submaps: dict[int, tuple[np.ndarray, object, list]] = {}
        self._graph_version = 0
        self._last_loop_kf = -10**9
        self.loop_closures = 0  # closures added to the graph
        self.loop_rejected = 0  # verified matches that failed the chain gate or contradicted another one
        # ... each as (keyframe, submap's first keyframe, the keyframe's pose in its frame, covariance), re-tested
        # against the final graph (verification.standing_rejections): those it still disagrees with disagree
        self._rejected_matches: list[tuple[int, int, np.ndarray, np.ndarray]] = []
        self.loop_closures_wide = 0  # closures (attempts) the second stage found, beyond the fixed search
        self.loop_rejected_wide = 0  # the second stage's verified matches that failed a gate or contradicted
        self.loop_unvouched = 0  # first-stage matches beyond every local window that the largest finds ambiguous
        self.marginal_calls = 0  # marginal covariances computed for first-stage matches (_vouched)
        self.place = PlaceRecognition(cfg.place)  # the third stage (its own counters)
        self._loop_edges: list[int] = []
        # Per loop attempt (verify_reached, verify_reached_rematch): (keyframe, the submaps relative to whose first
        # keyframe the largest window likely held its pose: the ones the attempt could find a revisit in)
        self._reached: list[tuple[int, np.ndarray]] = []
        self._chain_edges: list[int] = []  # the graph's chain (match) edges
        self.icp_unpaired = 0  # keyframe steps whose ICP paired too few points (keyframe_icp)
        self.icp_rejected = 0  # ... whose ICP failed the odometry's gate
        self.icp_replaced = 0  # ... whose chain edge took the ICP's pose
        self._solutions = 0  # solves applied (the nodes moved)
        self._path_cov: tuple[tuple[int, int, int], np.ndarray] | None = None  # (graph state, path_covariances)
        self._verification: tuple[tuple[int, int, int], Verification] | None = None  # (graph state, verification)
        self._chain_cov: list[np.ndarray] = []  # covariance of the chain edge into keyframe k + 1 (its frame)
        self.fallbacks = 0
        self.rejections = 0  # scans whose match failed the gate against the odometry prediction
        self.rebuilds = 0
        # The map matched in while a rebuilt one is held back (rebuild_check_offset): (grid, keyframe k's pose in
        # its frame, k)
        self._held: tuple[OccupancyGrid, np.ndarray, int] | None = None
        # The buffers of the matching maps that rebuilds replaced, let go one a scan (_replace_grid)
        self._retired: list[np.ndarray] = []
        self.rebuilds_held = 0  # rebuilt maps held back (rebuild_check_offset)
        self.rebuild_offsets: list[float] = []  # the check's offsets (m), one a rebuild
        self._resolve = False  # closures were added while a solve ran: solve again once it is applied
        self._loop_work = False  # this scan matched submaps for place recognition
        self.odom_yaw_bias = 0.0  # estimated heading bias of the odometry per moving step (rad)
        self._odom_acc = np.zeros(3)  # bias-corrected odometry since the last keyframe, in its frame
        self._odom_acc_cov = np.zeros((3, 3))
        # SlamConfig.final_submap_nodes: the graph of its last solve (the keyframes' nodes first, then one node a
        # map; None before), and its scan-to-map edges (added; of them kept by the back end)
        self.final_graph: PoseGraph | None = None
        self.final_map_edges = 0
        self.final_map_edges_kept = 0

    # ---------------------------------------------------------------- input
    def add_odometry(self, t: float, pose) -> None:
        self.odometry.add(t, pose)

    def process(self, t: float, scan, odom_pose) -> SlamResult:
        cfg = self.config
        if self._retired:
            self._retired.pop()
        t = scan_time(t)
        odom_pose = np.asarray(odom_pose, float)
        self.odometry.add(t, odom_pose)
        pts = scan_points(Scan.of(scan), cfg.min_range, cfg.max_range, cfg.laser_pose, self.odometry, t)
        if self.pose is None:
            self.pose = odom_pose.copy()
            self._last_odom = odom_pose
            self._insert_keyframe(t, pts)
            return self._result(t, 1.0, False, True, False)
        self._loop_work = False
        inc = relative(self._last_odom, odom_pose)
        moving = math.hypot(inc[0], inc[1]) > cfg.odom_sigma_xy  # standing still, the odometry does not drift
        u = inc - np.array([0.0, 0.0, self.odom_yaw_bias * moving])
        guess = compose(self.pose, u)
        self._accumulate_odometry(u, self.odometry_covariance(inc))
        self._propagate(self.pose[2], u, self.odometry_covariance(inc) if moving else np.zeros((3, 3)))
        self._last_odom = odom_pose
        if len(pts) < 10:  # nothing to match: dead-reckon
            self.pose = guess
            self._reference_scan(t)
            self._advance_update()
            return self._result(t, 0.0, False, False, False)
        use = self._match_index(pts)
        normals = self._surface_normals(pts)[use] if cfg.normal_gradient else None
        res = self._match(pts[use], guess, self.odometry_covariance(inc), normals)
        self.pose, self.covariance = res.pose, res.covariance
        self._observe(res.pose[:2], res.information)
        if moving and not res.rejected:  # the innovation is the bias left in the prediction, plus noise
            self.odom_yaw_bias -= wrap(res.pose[2] - guess[2]) / cfg.odom_bias_steps
        self.fallbacks += int(res.fallback)
        self.rejections += int(res.rejected)
        kf_pose = self.graph.nodes[-1]
        moved = relative(kf_pose, self.pose)
        updated = loop = False
        if math.hypot(moved[0], moved[1]) >= cfg.update_distance or abs(moved[2]) >= cfg.update_yaw:
            self._insert_keyframe(t, pts)
            updated = True
            if cfg.loop_closure:
                loop = self._try_loop_closure()
        else:
            self._reference_scan(t)
        if not self._loop_work:  # a scan that tried place recognition has done its share
            if cfg.loop_closure:
                self._prefetch_submap()
            self._advance_update()
        return self._result(t, res.score, res.fallback, updated, loop)

    def _match(self, pts: np.ndarray, guess: np.ndarray, prior_cov: np.ndarray,
               normals: np.ndarray | None = None) -> MatchResult:
        """The scan's match from the prediction `guess` (odometry covariance `prior_cov`; the points' surface
        `normals` where normal_gradient is on) in the matching map, or in the held map where one is (its frame tied
        to keyframe k's node: pose, covariance and information carried back into the map frame)."""
        floor = self.odometry_covariance(np.zeros(3))  # a step without motion (MatcherConfig.min_window_margin)
        if self._held is None:
            return self.matcher.match(self._grid.likelihood_fields(self.config.levels), pts, guess,
                                      prior_cov=prior_cov, normals=normals, floor_cov=floor)
        grid, anchor, k = self._held
        node = self.graph.nodes[k]
        res = self.matcher.match(grid.likelihood_fields(self.config.levels), pts,
                                 compose(anchor, relative(node, guess)), prior_cov=prior_cov, normals=normals,
                                 floor_cov=floor)
        c, s = math.cos(node[2] - anchor[2]), math.sin(node[2] - anchor[2])
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return MatchResult(compose(node, relative(anchor, res.pose)), rot @ res.covariance @ rot.T, res.score,
                           res.fallback, res.overlap, res.rejected, rot @ res.information @ rot.T,
                           res.prediction_score, res.evidence)

    def _rebuilt_agrees(self, grid: OccupancyGrid, k: int) -> bool:
        """Keyframe k's own scan, matched in the rebuilt `grid` from k's node (no prior), lands within
        rebuild_check_offset of the node: the graph is reconciled around the robot (offsets in rebuild_offsets)."""
        cfg = self.config
        node = self.graph.nodes[k]
        pts = self._match_points(self.keyframes[k].points.astype(float))
        res = self.matcher.match(grid.likelihood_fields(cfg.levels), pts, node, use_prior=False)
        offset = math.hypot(res.pose[0] - node[0], res.pose[1] - node[1])
        self.rebuild_offsets.append(offset)
        return offset <= cfg.rebuild_check_offset

    def odometry_covariance(self, inc: np.ndarray) -> np.ndarray:
        """Covariance of an odometry increment (dx, dy, dyaw) in the robot frame."""
        cfg = self.config
        d = math.hypot(inc[0], inc[1])
        sxy = cfg.odom_sigma_xy + cfg.odom_trans_frac * d
        syaw = cfg.odom_sigma_yaw + cfg.odom_rot_frac * abs(inc[2])
        cov = np.diag([sxy ** 2, sxy ** 2, syaw ** 2])
        if cfg.odom_sigma_along is not None and d > 0.0:  # along the step (c, s), then across it
            along = cfg.odom_sigma_along + cfg.odom_trans_frac * d
            c, s = inc[0] / d, inc[1] / d
            rot = np.array([[c, -s], [s, c]])
            cov[:2, :2] = rot @ np.diag([along ** 2, sxy ** 2]) @ rot.T
        return cov

    def _propagate(self, yaw: float, u: np.ndarray, q: np.ndarray) -> None:
        """EKF prediction of the propagated covariance: P <- J P Jᵀ + R q Rᵀ for pose ⊕ u (q: robot frame)."""
        c, s = math.cos(yaw), math.sin(yaw)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        d = rot[:2, :2] @ u[:2]
        jac = np.eye(3)
        jac[0, 2], jac[1, 2] = -d[1], d[0]
        self.propagated_covariance = jac @ self.propagated_covariance @ jac.T + rot @ q @ rot.T

    def _observe(self, xy: np.ndarray, information: np.ndarray) -> None:
        """The propagated covariance after a match at position xy, from the scan's own information I (map frame, no
        prior).

        A position direction is observed where I alone gives it a sigma below `observed_sigma` (I's eigen-directions),
        yaw where I says more about it than one odometry step's prior does (the matcher's floor). The map the scan
        matched is the robot's own, so a match tells the pose relative to that map, not to the world: in an observed
        direction the covariance becomes the match's (the EKF update P (1 + I_o P)⁻¹, I_o the information on the
        observed directions) plus the map's, taken as that of the best-known keyframe within matching reach (its
        propagated covariance when it was inserted, no direction below the grid's cell quantization) on those
        directions. An unobserved direction (along a bare
        corridor, an aisle between racking rows) keeps the odometry's accumulated uncertainty, and a map made while
        sliding there does not make the slide certain when its end wall comes into view; back among keyframes
        made while the pose was well known, it is that again.
        """
        cfg = self.config
        w, v = np.linalg.eigh(information[:2, :2])
        proj = np.zeros((3, 3))
        keep = v[:, w > cfg.observed_sigma ** -2]
        proj[:2, :2] = keep @ keep.T
        proj[2, 2] = float(information[2, 2] > cfg.odom_sigma_yaw ** -2)
        p = self.propagated_covariance
        # (P⁻¹ + I_o)⁻¹, written so that it holds for a singular P (the start)
        p = p @ np.linalg.inv(np.eye(3) + proj @ information @ proj @ p)
        kf_xy, trace = self._keyframe_positions()
        near = np.flatnonzero(np.hypot(*(kf_xy - xy).T) <= cfg.match_max_range)
        m = self._kf_propagated[int(near[np.argmin(trace[near])])].copy() if len(near) else np.zeros((3, 3))
        # The grid places each wall on its cell lattice, so the map is no surer than a cell's quantization in any
        # direction (uniform over a cell: resolution² / 12), whatever the keyframe stated: a floor, not a term
        # added per keyframe, so it does not grow from keyframe to keyframe.
        w, v = np.linalg.eigh(m[:2, :2])
        m[:2, :2] = (v * np.maximum(w, cfg.resolution ** 2 / 12.0)) @ v.T
        p = p + proj @ m @ proj
        self.propagated_covariance = 0.5 * (p + p.T)

    def _keyframe_positions(self) -> tuple[np.ndarray, np.ndarray]:
        """The keyframes' positions (as the graph has them) and their propagated covariances' position traces, as
        arrays: rebuilt after a solve moved the nodes, else extended by the keyframes added since."""
        n, arrays = len(self.graph.nodes), self._kf_arrays
        if arrays is None or arrays[0] != self._solutions:
            arrays = (self._solutions, np.zeros((0, 2)), np.zeros(0))
        if len(arrays[1]) < n:
            k = len(arrays[1])
            cov = np.asarray(self._kf_propagated[k:n])
            arrays = (self._solutions, np.vstack([arrays[1], np.asarray(self.graph.nodes[k:n])[:, :2]]),
                      np.r_[arrays[2], cov[:, 0, 0] + cov[:, 1, 1]])
        self._kf_arrays = arrays
        return arrays[1], arrays[2]

    def _accumulate_odometry(self, u: np.ndarray, q: np.ndarray) -> None:
        """Compose the increment u (covariance q, robot frame) onto the odometry since the last keyframe, first
        order: the accumulated yaw swings the new increment, the increment rotates into the keyframe's frame."""
        acc = self._odom_acc
        c, s = math.cos(acc[2]), math.sin(acc[2])
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        d = rot[:2, :2] @ u[:2]
        jac = np.eye(3)
        jac[0, 2], jac[1, 2] = -d[1], d[0]
        self._odom_acc_cov = jac @ self._odom_acc_cov @ jac.T + rot @ q @ rot.T
        self._odom_acc = compose(acc, u)

    def add_loop_edge(self, i: int, j: int, z, information) -> int:
        """A verified loop closure between keyframes i and j: a robust (DCS) edge of the pose graph."""
        e = self.graph.add_edge(i, j, z, information, robust=True)
        self._loop_edges.append(e)
        return e

    @property
    def loop_closures_accepted(self) -> int:
        """Closures in the graph the robust back end keeps (DCS scale at or above loop_reject_scale)."""
        self.finish()
        sc = self.graph.scales
        return int(sum(sc[e] >= self.config.loop_reject_scale for e in self._loop_edges))

    @property
    def loop_closures_rejected(self) -> int:
        """Verified closures that failed the chain gate, contradicted each other, or were switched off."""
        return len(self._loop_edges) - self.loop_closures_accepted + self.loop_rejected

    def consistency(self) -> tuple[bool, str]:
        """(consistent, message): the graph is inconsistent when its verified closures disagree: more than one in
        four of them (those in the graph and the matches rejected during the run) end with a residual its covariance
        makes improbable (chi-square above the chi2(3) 99.9 % quantile at the final nodes) or, rejected, are ones the
        final graph still disagrees with (verification.standing_rejections). Not every rejection: a match is
        rejected against the drifted estimate of its moment, and both of two that contradict each other are, the
        right one too (main until issue 13's truth table counted them all: csail and orebro seed 7, right maps,
        flagged; docs/slam.md, "The verdict against the truth"). Not the DCS scale: it falls below one half from
        chi-square 3 (phi = 1), which a right closure with a right covariance exceeds 39 % of the time, so it
        switched off closures of good maps (docs/slam.md, "More Radish logs"). The message names the closures that
        disagree and gives the other statistics of consistency_statistics()."""
        st = self.consistency_statistics()
        disagreeing = st["closure_chi2_over"] + st["closures_rejected_standing"]
        total = st["closures_added"] + st["closures_rejected"]
        named = ", ".join(([f"{i} -> {j}" for i, j in st["disagreeing"]]
                           + [f"{i} -> {j} (rejected)" for i, j in st["disagreeing_rejected"]])[:12])
        msg = (f"{disagreeing} of {total} loop closures disagree with the final graph{': ' + named if named else ''}"
               f"{', ...' if disagreeing > 12 else ''}; "
               f"{st['closures_kept']} loop closures kept, {st['closures_off']} switched off by the robust back end, "
               f"{st['closures_rejected']} rejected by the chain gate or as contradicting each other "
               f"({st['closures_rejected_standing']} of them still disagreeing with the final graph), "
               f"{st['closure_chi2_over']} of {st['closures_added']} with a residual chi2 above its 99.9 % quantile; "
               f"chain edges' chi2 per dof {st['chain_chi2_per_dof']}, per redundant dof "
               f"{st['chain_chi2_per_redundancy']} (closures {st['closure_chi2_per_redundancy']}); "
               f"mapped hits in free space {st['free_hits']} "
               f"(keyframes with more than {st['free_hits_kf_limit']:.0%} of theirs: {st['free_hit_keyframes']})")
        return total == 0 or disagreeing * 4 <= total, msg

    def consistency_statistics(self) -> dict:
        """Statistics of the optimised graph and map that a wrong map violates (docs/slam.md, "More Radish logs"):
        the closure counts; each closure's chi-square e^T Omega e at the final nodes (unscaled) against chi2(3) at
        p = 0.001, the quantile it exceeds once in 1,000 if its covariance is right; the chain (match and odometry)
        edges' chi-square per degree of freedom and, as the closures' (DCS-weighted), per redundant degree of freedom
        (PoseGraph.redundancy: the dof the solve left to the residuals; 1 when the stated covariances hold, where
        per dof is biased low by what the solve absorbed); and the map explaining its
        own scans: the share of mapped hits, keyframes at their optimised poses, that lie more than one cell (a
        mapped hit's precision, map_max_sigma_cells) from any occupied cell of the final map, in space other passes
        saw through (a double wall), overall and the share of keyframes where more than free_hits_kf_limit do."""
        self.finish()
        added = len(self._loop_edges)
        chi2 = self.graph.edge_chi2()
        loop = np.zeros(len(chi2), bool)
        loop[self._loop_edges] = True
        chain = ~loop
        r_loop, r_chain = self.graph.redundancy([loop, chain])
        shares, free_hits = self._hits_in_free_space()
        standing = standing_rejections(self.graph, self._rejected_matches, self.config.matcher.gate_chi2)
        limit = 0.1  # a keyframe with more than a tenth of its hits in free space: reported, not judged
        return {
            "closures_added": added, "closures_kept": self.loop_closures_accepted,
            "closures_off": added - self.loop_closures_accepted, "closures_rejected": self.loop_rejected,
            "closures_rejected_standing": len(standing),
            "disagreeing": [[int(k) for k in self.graph.edges[e][:2]] for e in self._loop_edges
                            if chi2[e] > CHI2_3_999],
            "disagreeing_rejected": [[int(self._rejected_matches[n][1]), int(self._rejected_matches[n][0])]
                                     for n in standing],
            "closures_wide": self.loop_closures_wide, "closures_wide_rejected": self.loop_rejected_wide,
            "closures_global": self.place.closures, "recognitions_global": self.place.recognitions,
            "closures_unvouched": self.loop_unvouched, "closures_held": self.place.held,
            "marginal_calls": self.marginal_calls,
            "closure_chi2_over": int(np.sum(chi2[loop] > CHI2_3_999)),
            "closure_chi2_median": round(float(np.median(chi2[loop])), 2) if added else 0.0,
            "chain_chi2_per_dof": round(float(chi2[chain].sum() / (3 * max(1, chain.sum()))), 3),
            "chain_chi2_per_redundancy": round(float(chi2[chain].sum()) / max(1e-9, r_chain), 3),
            "closure_chi2_per_redundancy": round(float(np.sum(self.graph.scales[loop] ** 2 * chi2[loop]))
                                                 / max(1e-9, r_loop), 3),
            "chain_chi2_over": round(float(np.mean(chi2[chain] > CHI2_3_999)), 4) if chain.any() else 0.0,
            "free_hits": round(free_hits, 4),
            "free_hits_kf_limit": limit,
            "free_hit_keyframes": round(float(np.mean(shares > limit)), 4) if len(shares) else 0.0,
            "free_hits_kf_p90": round(float(np.percentile(shares, 90)), 4) if len(shares) else 0.0,
            "verification": self.verification().as_dict(),
        }

    def verification(self) -> Verification:
        """Where the final graph cannot vouch for the map (slam/verification.py): keyframe pairs that may be a
        revisit but are more uncertain relative to each other than the loop search's largest window reaches (none
        reached with loop closure off). Once per graph state; message(): the reason, naming the keyframes."""
        self.finish()
        cfg = self.config
        key = (len(self.graph.nodes), len(self.graph.edges), self._solutions)
        if self._verification is None or self._verification[0] != key:
            reach = np.full(len(self.graph.nodes), cfg.loop_radius)  # a node without its scan (a graph made by hand)
            reach[:len(self.keyframes)] = [self._loop_radius(self._match_points(kf.points.astype(float)))
                                           for kf in self.keyframes]
            on = float(cfg.loop_closure)
            recorded = (cfg.verify_reached or cfg.verify_reached_rematch) and cfg.loop_closure
            pairs = unverified_revisits(self.graph, reach, cfg.loop_min_gap, cfg.submap_keyframes,
                                        on * cfg.loop_window_max_xy, on * cfg.loop_window_max_yaw,
                                        cfg.matcher.gate_chi2, self._reached_pairs() if recorded else None,
                                        (cfg.loop_window_xy, cfg.loop_window_yaw), flag_unreached=cfg.verify_reached)
            kept = [e for e in self._loop_edges if self.graph.scales[e] >= cfg.loop_reject_scale]
            lone = lone_closures(self.graph, kept, cfg.loop_window_max_xy, cfg.loop_window_max_yaw,
                                 cfg.matcher.gate_chi2)
            ends = [tuple(int(k) for k in self.graph.edges[e][:2]) for e in lone]
            v = with_lone_closures(pairs, ends, [c for c, e in zip(ends, lone) if not self._stands_out(e)])
            if cfg.verify_returns:
                v = with_returns(v, *self._disagreeing_returns(reach))
            if cfg.verify_reached_rematch and not cfg.verify_reached and v.unreached:
                v = with_reached(v, *self._disagreeing_reached(v.unreached))
            self._verification = (key, v)
        return self._verification[1]

    def _disagreeing_returns(self, reach: np.ndarray) -> tuple[int, list[tuple[int, int, int, float]]]:
        """verify_returns: (keyframes re-matched, the passes of them that disagree with the final graph). Each
        keyframe that may see a submap the loop search never tried from it (verification.return_pairs; `reach`
        per node, as the pairs' verdict takes it) held against the graph there (_held_units); disagreeing_passes
        of those."""
        cfg = self.config
        n = len(self.keyframes)
        pairs = return_pairs(np.array(self.graph.nodes)[:n], reach[:n], cfg.submap_keyframes, cfg.loop_min_gap,
                             cfg.loop_min_gap * cfg.update_distance)
        units = self._held_units(pairs)
        return len(units), disagreeing_passes(units)

    def _disagreeing_reached(self, unreached: list[tuple[int, int]]) -> tuple[int, list[tuple[int, int, int, float]]]:
        """verify_reached_rematch: (keyframes re-matched, the passes of them that disagree with the final graph).
        Each keyframe of an unreached pair's later submap (anchors (a, b): b .. b + submap_keyframes - 1) held
        against the graph in the submap from a (_held_units); disagreeing_passes per earlier submap, so a run is
        one pass over one place."""
        s = self.config.submap_keyframes
        n = len(self.keyframes)
        pairs = sorted({(k, a // s) for a, b in unreached for k in range(b, min(b + s, n))})
        units = self._held_units(pairs)
        passes = [p for a in sorted({u[1] for u in units}) for p in disagreeing_passes([u for u in units if u[1] == a])]
        return len(units), passes

    def _held_units(self, pairs: list[tuple[int, int]]) -> list[tuple[int, int, float, float]]:
        """(keyframe, its submap's first keyframe, chi-square, offset) of each (keyframe b, submap) of `pairs` whose
        scan matches there (_held_match: around the final graph's relative pose; the submap built afresh on the
        final nodes, no cache touched), held against the graph (held_disagreement under the match's covariance
        plus the final relative covariance); the pairs the match refuses left out."""
        if not pairs:
            return []
        s = self.config.submap_keyframes
        nodes = np.array(self.graph.nodes)
        keys = np.unique([k for b, sub in pairs for k in (b, sub * s)])
        at = {int(k): i for i, k in enumerate(keys)}
        cov = self.graph.relative_covariances(keys)
        fields: dict[int, list] = {}
        units = []
        for b, sub in pairs:
            a = sub * s
            if sub not in fields:
                fields[sub] = self._build_submap(sub, nodes[a:a + s])[0]
            pts = self._match_points(self.keyframes[b].points.astype(float))
            c = cov[at[a], at[b]]
            m = self._held_match(fields[sub], pts, relative(nodes[a], nodes[b]), c)
            if m is not None:
                units.append((b, a, *held_disagreement(nodes[a], nodes[b], m[0], m[1], c)))
        return units

    def _held_match(self, fields: list, pts: np.ndarray, guess: np.ndarray, graph_cov: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray] | None:
        """A scan's pose in a submap (`fields`) near `guess` and its covariance, if it holds across its strong axis
        (verify_returns): the correlative search over the gate's reach of graph_cov (sqrt(gate_chi2) sigma; at
        least the exclusion radius 0.3 m and the fine search's 0.05 rad, at most the fixed window), then the fine
        search and Gauss-Newton as _match_submap; the loop checks' score and overlap, the strong axis's sigma within
        loop_max_sigma, and both searches' margins with rivals counted only across that axis (margin_across: along
        a corridor every lengthwise pose is a rival). Else None."""
        cfg = self.config
        if not len(pts) or not np.all(np.isfinite(graph_cov)):
            return None
        k = math.sqrt(cfg.matcher.gate_chi2)
        window = min(max(k * math.sqrt(max(float(np.linalg.eigvalsh(graph_cov[:2, :2]).max()), 0.0)), 0.3),
                     cfg.loop_window_xy)
        window_yaw = min(max(k * math.sqrt(max(float(graph_cov[2, 2]), 0.0)), 0.05), cfg.loop_window_yaw)
        few = pts[:: max(1, len(pts) // 180)]
        seed, _, coarse, offs = correlative_volume(fields[-1], few, guess, window, window_yaw)
        seed2, _, fine, offs2 = correlative_volume(fields[1], few, seed, 0.5, 0.05)
        rel, _ = gauss_newton(fields, pts, seed2, cfg.matcher)
        cov = self._match_covariance(fields, pts, rel)
        if cov is None:
            return None
        w, v = np.linalg.eigh(cov[:2, :2])
        if math.sqrt(max(float(w[0]), 0.0)) > cfg.loop_max_sigma:
            return None
        if (margin_across(coarse, offs, fields[-1].cell, v[:, 0]) < cfg.loop_min_margin
                or margin_across(fine, offs2, fields[1].cell, v[:, 0]) < cfg.loop_min_margin):
            return None
        return rel, cov

    def _stands_out(self, edge: int) -> bool:
        """Closure `edge` (old keyframe i -> new j) re-matched at the end: j's scan in the largest window round its
        final pose in the submap holding i (_match_submap: its aliasing margin for that window) is found where the
        closure puts it (within loop_agreement), as _vouched asks of a match whose window likely misses the truth.
        A node without its scan (a graph made by hand) cannot be re-matched: not vouched for."""
        cfg = self.config
        i, j, z = self.graph.edges[edge][:3]
        if max(i, j) >= len(self.keyframes):
            return False
        nodes = np.array(self.graph.nodes)
        sub = i // cfg.submap_keyframes
        anchor = nodes[sub * cfg.submap_keyframes]
        pts = self._match_points(self.keyframes[j].points.astype(float))
        m = self._match_submap(sub, anchor, pts, cfg.loop_window_max_xy, cfg.loop_window_max_yaw,
                               relative(anchor, nodes[j]))
        return m is not None and math.hypot(*(compose(anchor, m[0])[:2] - compose(nodes[i], z)[:2])) \
            <= cfg.loop_agreement

    def _hits_in_free_space(self, max_keyframes: int = 400) -> tuple[np.ndarray, float]:
        """(per scored keyframe, overall) share of mapped hits, at the keyframes' optimised poses, in net-free
        cells of the final map (log-odds < 0) with no occupied cell among their 8 neighbours; at most about
        max_keyframes keyframes, evenly strided, bound the cost."""
        grid = self.grid
        occ = np.pad(grid.occupied(), 1)
        near_occ = np.zeros_like(occ)
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                near_occ |= np.roll(np.roll(occ, dr, 0), dc, 1)
        contradicted = (grid.logodds < 0.0) & ~near_occ[1:-1, 1:-1]
        rows, cols = grid.shape
        shares, n_hits, n_bad = [], 0, 0
        for k in range(0, len(self.keyframes), max(1, len(self.keyframes) // max_keyframes)):
            kf = self.keyframes[k]
            c = grid.cell_of(transform_points(self.graph.nodes[k], kf.points[kf.mapped].astype(float)))
            if not len(c):
                continue
            c = c[(c[:, 0] >= 0) & (c[:, 1] >= 0) & (c[:, 0] < cols) & (c[:, 1] < rows)]
            bad = int(contradicted[c[:, 1], c[:, 0]].sum())
            shares.append(bad / len(kf.points[kf.mapped]))
            n_hits += int(kf.mapped.sum())
            n_bad += bad
        return np.array(shares), n_bad / max(1, n_hits)

    # ---------------------------------------------------------------- output
    @property
    def scans_processed(self) -> int:
        """Scans processed so far: the rows of `trajectory`, in their order."""
        return len(self._online)

    def trajectory(self, corrected: bool = True) -> np.ndarray:
        """(t, x, y, yaw) per processed scan; corrected re-expresses each scan on its keyframe's optimised pose."""
        self.finish()
        if corrected:
            rows = [(t, *compose(self.graph.nodes[k], rel)) for t, k, rel in self._scan_refs]
        else:
            rows = [(t, *p) for t, p in self._online]
        return np.array(rows, float).reshape(-1, 4)

    # ---------------------------------------------------------------- internals
    def _result(self, t, sc, fallback, updated, loop) -> SlamResult:
        self._online.append((t, self.pose.copy()))
        return SlamResult(t, self.pose.copy(), self.covariance.copy(), sc, fallback, updated, loop,
                          self.propagated_covariance.copy())

    def _match_points(self, pts: np.ndarray) -> np.ndarray:
        return pts[self._match_index(pts)]

    def _match_index(self, pts: np.ndarray) -> np.ndarray:
        """Which of a scan's points are matched (in beam order): those within match_max_range, or the nearest
        match_min_points, strided down to max_match_points."""
        cfg = self.config
        r = np.hypot(*(pts - np.asarray(cfg.laser_pose[:2])).T)
        near = np.flatnonzero(r <= cfg.match_max_range)
        if len(near) < cfg.match_min_points:
            near = np.sort(np.argsort(r, kind="stable")[:cfg.match_min_points])
        return near[::max(1, int(math.ceil(len(near) / cfg.max_match_points)))]

    def _surface_normals(self, pts: np.ndarray) -> np.ndarray:
        """The scan's surface normals in the base frame (scan.surface_normals), the fit's tolerance from the range
        noise at each point's range."""
        r = np.hypot(*(pts - np.asarray(self.config.laser_pose[:2])).T)
        return surface_normals(pts, NORMAL_MAX_GAP, NORMAL_TOLERANCE * self.range_sigma(r))

    def range_sigma(self, r: np.ndarray) -> np.ndarray:
        """The sensor's range noise (1 sigma, m) at ranges r."""
        return self.config.range_sigma_const + self.config.range_sigma_rel * r

    def normal_sigma(self, points: np.ndarray, sensor: np.ndarray, yaw_sigma: float) -> np.ndarray:
        """Expected error (1 sigma) of each hit normal to the surface it hit: the range error moves a hit along the
        beam, sigma_r(r) sin(alpha) across the surface (alpha = angle between beam and surface), a yaw error moves it
        across the beam, r sigma_yaw cos(alpha); where the surface is not known (a depth jump), the larger of both."""
        d = points - sensor
        r = np.hypot(d[:, 0], d[:, 1])
        sin_a = incidence_sin(points, d, r)
        s_r, s_t = self.range_sigma(r), r * yaw_sigma
        known = ~np.isnan(sin_a)
        sin_a = np.where(known, sin_a, 1.0)
        cos_a = np.sqrt(np.clip(1.0 - sin_a ** 2, 0.0, 1.0))
        return np.where(known, np.hypot(s_r * sin_a, s_t * cos_a), np.maximum(s_r, s_t))

    def mapped_hits(self, kf: Keyframe) -> np.ndarray:
        """Which of a keyframe's hits go into the map: within map_max_range, and precise to a cell across the
        surface they hit (map_max_sigma_cells)."""
        cfg = self.config
        r = np.hypot(*(kf.points - kf.sensor).T)
        sig = self.normal_sigma(kf.points.astype(float), kf.sensor, kf.yaw_sigma)
        return (r <= cfg.map_max_range) & (sig <= cfg.map_max_sigma_cells * cfg.resolution)

    def _reference_scan(self, t: float) -> None:
        k = len(self.graph.nodes) - 1
        self._scan_refs.append((t, k, relative(self.graph.nodes[k], self.pose)))

    def _insert_keyframe(self, t: float, pts: np.ndarray) -> None:
        sensor = np.array(self.config.laser_pose[:2], float)
        kf = Keyframe(t, pts.astype(np.float32), sensor, math.sqrt(max(float(self.covariance[2, 2]), 0.0)))
        kf.mapped = self.mapped_hits(kf)
        kf.ray_length = float(np.hypot(*(kf.points[kf.mapped] - sensor).T).sum())
        self.keyframes.append(kf)
        self._kf_propagated.append(self.propagated_covariance.copy())
        k = self.graph.add_node(self.pose)
        if k > 0:
            info = self._chain_information(k - 1)
            self._chain_cov.append(np.linalg.inv(info))
            z = relative(self.graph.nodes[k - 1], self.pose)
            if self.config.keyframe_icp:
                z = self._checked_by_icp(k - 1, z, self._chain_cov[-1])
            self._chain_edges.append(self.graph.add_edge(k - 1, k, z, info))
            # The odometry since the last keyframe as an edge of its own: a match that slid to a wrongly fitting
            # place is then contested in the graph by what the wheels measured, and a closure's correction can
            # go where the two disagree.
            self.graph.add_edge(k - 1, k, self._odom_acc.copy(),
                                np.linalg.inv(edge_covariance(self._odom_acc_cov, self._odom_acc[2])))
        self._odom_acc = np.zeros(3)
        self._odom_acc_cov = np.zeros((3, 3))
        self._integrate(self._grid, self.pose, self.keyframes[-1])
        if self._held is not None:
            grid, anchor, j = self._held
            self._integrate(grid, compose(anchor, relative(self.graph.nodes[j], self.pose)), self.keyframes[-1])
        self._scan_refs.append((t, k, np.zeros(3)))

    def _checked_by_icp(self, prev: int, z: np.ndarray, cov: np.ndarray) -> np.ndarray:
        """The chain edge's pose z (keyframe prev's frame; covariance cov in the new keyframe's frame), checked by the
        new scan aligned to keyframe prev's own scan (point-to-line ICP from the odometry since prev): ICP's pose
        where the two fail the chi-square gate against each other and the ICP is the nearer to the odometry (both
        Mahalanobis, the odometry's covariance plus each one's own), i.e. of the three measurements of the step the
        match is the odd one; else z. The ICP's covariance (its Hessian with the measured residual, σ 1-2 mm and
        1 mrad on intel) only decides the vote: as an edge of its own it outweighed the closures (docs/slam.md)."""
        cfg = self.config
        odo, odo_cov = self._odom_acc, self._odom_acc_cov
        res = point_to_line_icp(self.keyframes[prev].points, self.keyframes[-1].points, odo, cfg.icp)
        if res is None:
            self.icp_unpaired += 1
            return z
        to_icp = mahalanobis2(res.pose - odo, odo_cov + res.covariance)
        if to_icp > cfg.matcher.gate_chi2:
            self.icp_rejected += 1
            return z
        apart = mahalanobis2(relative(z, res.pose), cov + edge_covariance(res.covariance, res.pose[2]))
        to_match = mahalanobis2(z - odo, odo_cov + edge_covariance(cov, -z[2]))  # cov back into prev's frame
        if apart <= cfg.matcher.gate_chi2 or to_icp >= to_match:
            return z
        self.icp_replaced += 1
        return res.pose

    def _chain_information(self, prev: int) -> np.ndarray:
        """Information of the edge from keyframe `prev` to the new one: the new keyframe's match covariance against
        the map, in the new keyframe's frame (where the graph measures the edge's error), plus a floor.
        It keeps the matcher's anisotropy: along a bare corridor the position is loose and a loop correction goes
        there, instead of bending the corridors."""
        cfg = self.config
        cov = edge_covariance(self.covariance, self.pose[2])
        cov += np.diag([cfg.edge_sigma_xy ** 2, cfg.edge_sigma_xy ** 2, cfg.edge_sigma_yaw ** 2])
        return np.linalg.inv(cov)

    def _integrate(self, grid: OccupancyGrid, pose, kf: Keyframe) -> None:
        self._integrate_many(grid, [pose], [kf])

    def _integrate_many(self, grid: OccupancyGrid, poses, kfs: list[Keyframe]) -> None:
        """Keyframes kfs at poses into grid, in order (OccupancyGrid.integrate_many: the same as one by one)."""
        grid.integrate_many([(transform_points(p, kf.sensor[None, :])[0], transform_points(p, kf.points[kf.mapped]))
                             for p, kf in zip(poses, kfs)])

    @property
    def grid(self) -> OccupancyGrid:
        """The map with every keyframe at its optimised pose (a solve or rebuild still under way is completed first)."""
        self.finish()
        self._integrate_many(self._grid, [self.graph.nodes[k] for k in self._pending],
                             [self.keyframes[k] for k in self._pending])
        self._pending = []
        return self._grid

    def rebuild_map(self) -> None:
        """Re-integrate the keyframes within match_max_range of the robot (what the next matches can see) at their
        optimised poses into a fresh grid; `grid` adds the others when the full map is asked for.

        Until the robot returns to an old place, the map it matches against is then what it mapped since: a
        running local map, with the old places coming back at the next closure there. Old keyframes far from the
        robot carry whatever error the graph still has there, and matching against them pulls the estimate."""
        self.finish()
        self.rebuilds += 1
        self._replace_grid(self._grid.empty_like())
        nodes = np.array(self.graph.nodes)
        dist = np.hypot(nodes[:, 0] - self.pose[0], nodes[:, 1] - self.pose[1])
        near = np.flatnonzero(dist <= self.config.rebuild_radius)
        self._integrate_many(self._grid, nodes[near], [self.keyframes[k] for k in near])
        # The rest in time order, so what faded from the map stays faded.
        done = set(near.tolist())
        self._pending = [k for k in range(len(nodes)) if k not in done]

    def _submap_cached(self, s: int, nodes) -> bool:
        """Submap s's fields are cached for the graph whose nodes are `nodes`: built on demand since the last map
        rebuild (kept until the next one, as the closures were found with them), or prefetched on these nodes."""
        cached = self._submap_cache.get(s)
        if not cached:
            return False
        if cached[3] is None:
            return cached[0] == self._graph_version
        k0 = s * self.config.submap_keyframes
        return np.array_equal(cached[3], np.array(nodes[k0:k0 + self.config.submap_keyframes]))

    def _submap_fields(self, s: int, nodes=None):
        """Likelihood fields of submap s, built in the frame of its first keyframe; with `nodes` (the graph's node
        poses), a prefetch."""
        prefetch = nodes is not None
        nodes = self.graph.nodes if nodes is None else nodes
        if self._submap_cached(s, nodes):
            if not prefetch:  # now as if built here
                self._submap_cache[s] = (self._graph_version, *self._submap_cache[s][1:3], None)
            return self._submap_cache[s][1]
        k0 = s * self.config.submap_keyframes
        own = np.array(nodes[k0:k0 + self.config.submap_keyframes])
        solved = self._solved_submaps.pop(s, None)
        if solved is not None and np.array_equal(solved[0], own):  # built on these very nodes: the same fields
            fields, poses = solved[1:]
        else:
            fields, poses = self._build_submap(s, own)
        self._submap_cache[s] = (self._graph_version, fields, poses, own if prefetch else None)
        return fields

    def _build_submap(self, s: int, own: np.ndarray) -> tuple[list, list]:
        """Submap s's likelihood fields and its keyframes' poses in its first one's frame, its keyframes at the
        node poses `own`."""
        grid = OccupancyGrid(self.config.resolution, surface_max_gap=self.config.surface_max_gap,
                             **_surface_follow(self.config))
        poses = [relative(own[0], p) for p in own]
        k0 = s * self.config.submap_keyframes
        self._integrate_many(grid, poses, self.keyframes[k0:k0 + len(poses)])
        return grid.likelihood_fields(self.config.levels), poses

    def _prefetch_solved(self) -> None:
        """On the scan a solve ends, if its result will bring a map rebuild: build, on the solved nodes, the fields
        of the submap the first attempt after the rebuild's apply will likely try first (the nearest candidate of
        where the robot will then be), if it costs more than solved_prefetch_min_m. The apply makes every submap
        built for the attempts stale, and the attempt right after it would build both its candidates in one scan.
        Exact: used only by a build on nodes equal to those (the apply copies the solved nodes)."""
        g, cfg = self.graph, self.config
        sol = g.solution
        n0 = len(sol)
        self._solved_submaps = {}
        if n0 < 2 or np.hypot(*(sol[:, :2] - np.array(g.nodes[:n0])[:, :2]).T).max() <= cfg.rebuild_tolerance:
            return  # no rebuild: the submaps built for the attempts stay in use
        here = compose(sol[-1], relative(g.nodes[n0 - 1], self.pose))
        radius = self._loop_radius(self._match_points(self.keyframes[-1].points.astype(float)))
        for s in self._loop_candidates(len(g.nodes) - 1, sol, here, radius)[0][:1]:
            k0 = int(s) * cfg.submap_keyframes
            kfs = self.keyframes[k0:k0 + cfg.submap_keyframes]
            if sum(kf.ray_length + cfg.rebuild_keyframe_cost_m for kf in kfs) > cfg.solved_prefetch_min_m:
                own = np.array(sol[k0:k0 + cfg.submap_keyframes])
                self._solved_submaps[int(s)] = (own, *self._build_submap(int(s), own))

    def _loop_radius(self, pts: np.ndarray) -> float:
        """How far from the estimate a submap's centre (or, with loop_candidate_nearest, a keyframe) may be for the scan
        (match points `pts`) to see into it."""
        reach = float(np.median(np.hypot(*(pts - np.asarray(self.config.laser_pose[:2])).T))) if len(pts) else 0.0
        return max(self.config.loop_radius, reach)

    def _path_covariances(self, cur: int) -> np.ndarray:
        """Covariance of keyframe cur's pose given each keyframe's (map frame), along the least uncertain path of
        chain edges and closures (PoseGraph.path_covariances, closures weighted as the last solve left them);
        computed once per graph state (a few ms a graph of 2,000 keyframes)."""
        key = (cur, len(self.graph.edges), self._solutions)
        if self._path_cov is None or self._path_cov[0] != key:
            nodes = np.array(self.graph.nodes)
            self._path_cov = (key, self.graph.path_covariances(cur, np.r_[self._chain_edges, self._loop_edges],
                                                               nodes))
        return self._path_cov[1]

    def _submap_centres(self, cur: int, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The centres (mean keyframe position) and anchors (first keyframe's pose) of the submaps place
        recognition may try from keyframe cur: whole submaps ending loop_min_gap keyframes before it."""
        cfg = self.config
        n_sub = min(cur - cfg.loop_min_gap, len(nodes)) // cfg.submap_keyframes
        if n_sub <= 0:
            return np.zeros((0, 2)), np.zeros((0, 3))
        nodes = nodes[:n_sub * cfg.submap_keyframes]
        return (nodes[:, :2].reshape(n_sub, cfg.submap_keyframes, 2).mean(axis=1),
                nodes[::cfg.submap_keyframes])

    def _loop_candidates(self, cur: int, nodes: np.ndarray, pose: np.ndarray, radius: float
                         ) -> tuple[np.ndarray, np.ndarray]:
        """Submaps place recognition tries first from keyframe cur at `pose` (given the node poses), nearest
        centre first: at most two, centres within `radius`; and their anchors. With loop_candidate_nearest those
        with a keyframe within `radius` (min_k |p_k - pose| <= radius over its keyframe positions p_k), still
        ranked by centre."""
        centre, anchors = self._submap_centres(cur, nodes)
        if not len(centre):
            return np.zeros(0, int), np.zeros((0, 3))
        dist = np.hypot(centre[:, 0] - pose[0], centre[:, 1] - pose[1])
        if self.config.loop_candidate_nearest:
            n = self.config.submap_keyframes
            xy = nodes[:len(centre) * n, :2].reshape(len(centre), n, 2)
            seen = np.flatnonzero(np.hypot(xy[..., 0] - pose[0], xy[..., 1] - pose[1]).min(axis=1) <= radius)
            near = seen[np.argsort(dist[seen], kind="stable")][:2]
        else:
            near = np.argsort(dist)[:2]
            near = near[dist[near] <= radius]
        return near, anchors[near]

    def _wide_loop_candidates(self, cur: int, nodes: np.ndarray, pose: np.ndarray, radius: float, recent: bool
                              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The second stage's submaps from keyframe cur at `pose`, for an attempt the fixed search found nothing
        in: at most two, those whose centre may lie within `radius` of the robot given the uncertainty of cur
        relative to the submap's first keyframe (the centre's distance beyond the radius, a Mahalanobis test along
        its direction against that covariance, capped by the largest window) and where that uncertainty reaches
        beyond the fixed window (else the first stage has searched all it allows) but not beyond the largest
        (_window_covers); most likely first (then nearest). Their anchors, those covariances and the windows (m,
        rad) they size (_loop_window)."""
        cfg = self.config
        centre, anchors = self._submap_centres(cur, nodes)
        n_sub = len(centre)
        if not n_sub:
            return np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 2))
        delta = centre - pose[:2]
        dist = np.hypot(delta[:, 0], delta[:, 1])
        cov = self._path_covariances(cur)[:n_sub * cfg.submap_keyframes:cfg.submap_keyframes]
        u = delta / np.maximum(dist, 1e-9)[:, None]
        var = np.einsum("ki,kij,kj->k", u, np.nan_to_num(cov[:, :2, :2], posinf=1e18), u)
        beyond = np.maximum(dist - radius, 0.0)
        m2 = beyond ** 2 / np.maximum(var, 1e-18)
        ok = np.flatnonzero((m2 <= cfg.matcher.gate_chi2) & (beyond <= cfg.loop_window_max_xy))
        windows = np.array([self._loop_window(cov[k], recent) for k in ok]).reshape(-1, 2)
        wide = (windows[:, 0] > cfg.loop_window_xy) | (windows[:, 1] > cfg.loop_window_yaw)
        # A window capped below the uncertainty's reach need not hold the true pose: its best is then the best of
        # wrong places, so the second stage searches only where the window covers the reach (with loop_likely_windows,
        # or where it likely holds the true pose).
        covers = [self._window_covers(cov[k]) or (cfg.loop_likely_windows and self._window_probability(cov[k]) >= 0.5)
                  for k in ok]
        wide &= np.array(covers, bool).reshape(-1)
        ok, windows = ok[wide], windows[wide]
        order = np.lexsort((dist[ok], m2[ok]))[:2]
        near = ok[order]
        return near, anchors[near], cov[near], windows[order]

    def _reachable_submaps(self, cur: int) -> np.ndarray:
        """The submaps (indices) relative to whose first keyframe keyframe cur's uncertainty (the path covariance,
        as the second stage uses it) leaves the largest window more likely to hold its true pose than to miss it
        (_window_probability at least one half, the bound _vouched holds a first-stage match to): those its loop
        attempt could find a revisit in."""
        cfg = self.config
        cov = self._path_covariances(cur)[:cur:cfg.submap_keyframes]
        return np.flatnonzero(window_probabilities(cov, cfg.loop_window_max_xy, cfg.loop_window_max_yaw)
                              >= 0.5).astype(np.int32)

    def _reached_pairs(self) -> np.ndarray:
        """reached[a, b] over submap pairs: a loop attempt of a keyframe in submap b could find a revisit in submap a
        (_reached), or a closure joins them (symmetric)."""
        s = self.config.submap_keyframes
        n = -(-len(self.graph.nodes) // s)
        reached = np.zeros((n, n), bool)
        for cur, subs in self._reached:
            reached[subs, cur // s] = True
        for e in self._loop_edges:
            i, j = self.graph.edges[e][:2]
            reached[i // s, j // s] = True
        return reached | reached.T

    def _window_covers(self, cov: np.ndarray) -> bool:
        """The largest window (loop_window_max_*) holds the gate's reach of the uncertainty `cov` (sqrt(gate_chi2)
        sigma on the largest axis, and in yaw)."""
        cfg = self.config
        if not np.all(np.isfinite(cov)):
            return False
        k2 = cfg.matcher.gate_chi2
        return (k2 * float(np.linalg.eigvalsh(cov[:2, :2]).max()) <= cfg.loop_window_max_xy ** 2
                and k2 * float(cov[2, 2]) <= cfg.loop_window_max_yaw ** 2)

    def _loop_window(self, cov: np.ndarray, recent: bool) -> tuple[float, float]:
        """Correlative search half-widths (m, rad) for the uncertainty `cov` of the estimate relative to a submap:
        as far as the gate reaches (sqrt(gate_chi2) sigma on the largest axis), at least the fixed window (the
        smaller one shortly after a closure), at most loop_window_max_*."""
        cfg = self.config
        k2 = cfg.matcher.gate_chi2
        xy = cfg.loop_recent_max_correction + 0.2 if recent else cfg.loop_window_xy
        if not np.all(np.isfinite(cov)):
            return cfg.loop_window_max_xy, cfg.loop_window_max_yaw
        reach_xy = math.sqrt(k2 * max(float(np.linalg.eigvalsh(cov[:2, :2]).max()), 0.0))
        reach_yaw = math.sqrt(k2 * max(float(cov[2, 2]), 0.0))
        return (min(max(xy, reach_xy), cfg.loop_window_max_xy),
                min(max(cfg.loop_window_yaw, reach_yaw), cfg.loop_window_max_yaw))

    def _prefetch_submap(self) -> None:
        """Build the fields of one submap the next place recognition will likely try (a nearest candidate not
        cached), on a scan with no closure work, so an attempt finds them cached instead of building two in one
        scan. Not while a map rebuild takes its share of the scan, nor once a solve has ended (its result moves
        the nodes; _prefetch_solved). Exact: a prefetched submap is used only if the graph's nodes are the ones it
        was built on."""
        if not (self._update is None or self.graph.solving):
            return
        nodes = np.array(self.graph.nodes)
        radius = self._loop_radius(self._match_points(self.keyframes[-1].points.astype(float)))
        for s in self._loop_candidates(len(nodes) - 1, nodes, self.pose, radius)[0]:
            if not self._submap_cached(int(s), nodes):
                self._submap_fields(int(s), nodes)
                return

    def _match_submap(self, sub: int, anchor: np.ndarray, pts: np.ndarray, window: float, window_yaw: float,
                      guess: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray] | None:
        """Place recognition: the current scan's pose in submap `sub`'s frame and its covariance, or None if not
        found for sure. Two independent checks: the correlative search's best must stand out from any pose farther
        than its exclusion radius on two resolutions (no aliasing), and the refined match must fit the submap's known
        space well over most of the scan.

        A window larger than the fixed one is searched by branch and bound (same best pose, same aliasing test),
        and its best must stand out by more: the best of N wrong poses rises with the window as the maximum of N
        noisy scores does, about sqrt(2 ln N) spreads, so the margin grows by sqrt(ln N / ln N_fixed). The window is
        centred on `guess` (the scan's pose in the submap's frame), by default the estimate's."""
        cfg = self.config
        fields = self._submap_fields(sub)
        guess = relative(anchor, self.pose) if guess is None else guess
        few = pts[:: max(1, len(pts) // 180)]
        margin = cfg.loop_min_margin
        if window > cfg.loop_window_xy or window_yaw > cfg.loop_window_yaw:
            cell, rmax = fields[-1].cell, float(np.hypot(few[:, 0], few[:, 1]).max())
            margin *= math.sqrt(math.log(window_poses(cell, rmax, window, window_yaw))
                                / math.log(window_poses(cell, rmax, cfg.loop_window_xy, cfg.loop_window_yaw)))
            seed, best, runner_up = branch_and_bound_search(fields[-1], few, guess, window, window_yaw, 0.3, margin)
        else:
            seed, best, runner_up = correlative_search(fields[-1], few, guess, window, window_yaw)
        seed2, best2, runner_up2 = correlative_search(fields[1], few, seed, 0.5, 0.05)
        if best - runner_up < margin or best2 - runner_up2 < margin:
            return None  # another place in the window fits almost as well: aliasing, not recognition
        rel, _ = gauss_newton(fields, pts, seed2, cfg.matcher)
        cov = self._loop_covariance(fields, pts, rel)
        return None if cov is None else (rel, cov)

    def _loop_covariance(self, fields: list, pts: np.ndarray, rel: np.ndarray) -> np.ndarray | None:
        """A loop match's covariance if the match passes the loop checks: _match_covariance's, and a translation
        sigma below loop_max_sigma on every axis; else None."""
        cov = self._match_covariance(fields, pts, rel)
        if cov is None or math.sqrt(max(np.linalg.eigvalsh(cov[:2, :2]))) > self.config.loop_max_sigma:
            return None
        return cov

    def _match_covariance(self, fields: list, pts: np.ndarray, rel: np.ndarray) -> np.ndarray | None:
        """A loop match's covariance (inverse scan information, finite) if its score and overlap in the map's known
        space pass the loop checks; else None."""
        cfg = self.config
        sc, overlap = score_overlap(fields[0], pts, rel)
        if sc < cfg.loop_min_score or overlap < cfg.loop_min_overlap:
            return None
        try:
            cov = np.linalg.inv(scan_information(fields[1], pts, rel, cfg.matcher))
        except np.linalg.LinAlgError:
            return None
        return cov if np.all(np.isfinite(cov)) else None

    def _tie_to_support(self, k0: int, rel: np.ndarray, cov: np.ndarray, cur: int = -1
                        ) -> tuple[int, np.ndarray, np.ndarray]:
        """A closure of keyframe cur found in the submap that begins at keyframe k0 (cur's pose `rel` and its
        covariance, in k0's frame), re-expressed on the submap keyframe whose mapped hits the scan's points land on
        most: the scan was matched against that part of the submap, so the edge does not carry the submap's own chain
        from k0 there."""
        poses = self._submap_cache[k0 // self.config.submap_keyframes][2]
        scan = transform_points(rel, self._match_points(self.keyframes[cur].points.astype(float)))
        hits = [transform_points(p, kf.points[kf.mapped].astype(float))
                for p, kf in zip(poses, self.keyframes[k0:k0 + len(poses)])]
        n = supporting_keyframe(scan, hits, 2 * self.config.resolution)
        return k0 + n, relative(poses[n], rel), edge_covariance(cov, poses[n][2])

    def _chain_covariance(self, a: int, b: int) -> np.ndarray:
        """Covariance (map frame) of keyframe b's pose given keyframe a's, propagated along the chain edges
        a..b (first order; closures ignored, so it is on the loose side): edge k's error is in keyframe k + 1's
        frame, and its yaw swings the rest of the path about keyframe k + 1."""
        nodes = np.array(self.graph.nodes[a:b + 1])
        cov = np.array(self._chain_cov[a:b])
        th = nodes[1:, 2]
        c, s = np.cos(th), np.sin(th)
        lever = nodes[-1, :2] - nodes[1:, :2]
        jac = np.zeros((b - a, 3, 3))
        jac[:, 0, 0], jac[:, 0, 1], jac[:, 1, 0], jac[:, 1, 1] = c, -s, s, c
        jac[:, 0, 2], jac[:, 1, 2], jac[:, 2, 2] = -lever[:, 1], lever[:, 0], 1.0
        return np.einsum("kij,kjl,kml->im", jac, cov, jac)

    def _verified_closures(self, cur: int, pts: np.ndarray, tries) -> list | None:
        """Place recognition of keyframe cur (match points `pts`) in each of `tries` (submap, anchor, window xy,
        window yaw, path covariance or None): (submap's first keyframe, relative pose, covariance, implied current
        pose) of the verified ones, or None if they contradict each other. The correction must fit the drift the
        chain since the submap can have accumulated: a Mahalanobis test of the implied pose against the chain's
        covariance plus the match's (in the map frame). One searched with a path covariance (the second stage) must
        also pass that test against it, and its correction must lie beyond the fixed window: the second stage is
        for an estimate farther off than the first searches, and within that window the first stage's candidates
        and search decide, as before the second existed. Two submaps that put the robot in different places cannot
        both be right, and nothing here says which one is: both are dropped. Which closure to believe is the back
        end's call, never "least motion wins". Failures are counted in loop_rejected (first stage) or
        loop_rejected_wide (second; a correction within the fixed window is not counted)."""
        cfg = self.config
        found = []
        for sub, anchor, window, window_yaw, path_cov in tries:
            m = self._match_submap(int(sub), anchor, pts, window, window_yaw)
            if m is None:
                continue
            implied = compose(anchor, m[0])
            k0 = int(sub) * cfg.submap_keyframes
            c, s_ = math.cos(anchor[2]), math.sin(anchor[2])
            rot = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
            match_cov = rot @ m[1] @ rot.T
            gates = [self._chain_covariance(k0, cur) + match_cov]
            if path_cov is not None:
                gates.append(path_cov + match_cov)
            d = implied - self.pose
            if path_cov is not None and (math.hypot(d[0], d[1]) <= cfg.loop_window_xy
                                         and abs(wrap(d[2])) <= cfg.loop_window_yaw):
                continue  # within the fixed window: the first stage's to find, not the second's (not counted)
            if any(mahalanobis2(d, g) > cfg.matcher.gate_chi2 for g in gates):
                if path_cov is None:
                    self.loop_rejected += 1
                    self._rejected_matches.append((cur, k0, m[0], m[1]))
                else:
                    self.loop_rejected_wide += 1
                continue
            found.append((k0, m[0], m[1], implied))
        if any(math.hypot(a[3][0] - b[3][0], a[3][1] - b[3][1]) > cfg.loop_agreement
               for a in found for b in found):
            if tries and tries[0][4] is None:
                self.loop_rejected += len(found)
                self._rejected_matches += [(cur, k0, rel, cov) for k0, rel, cov, _ in found]
            else:
                self.loop_rejected_wide += len(found)
            return None
        return found

    def _vouched(self, cur: int, pts: np.ndarray, nodes: np.ndarray, found: list) -> tuple[list, list]:
        """The first stage's verified matches `found` of keyframe cur, split into those kept and those held for a
        second recognition (PlaceRecognition.corroborate). Where the uncertainty of keyframe cur relative to a
        match's submap is such that even the largest window (loop_window_max_*) around the estimate more likely
        misses the true pose than holds it (_window_probability below one half: a long loop's return, a region a
        global closure left uncertain), whatever verifies in the fixed window is more likely a look-alike (a
        corridor revisited 10 m off) than the place. Such a match must stand out in the largest window too (its
        stricter margin) at the same pose (within loop_agreement), else it is dropped (counted in loop_unvouched:
        ambiguous, not a disagreement); if it does, it is held to the third stage's standard: a second
        recognition, in another submap, must agree. Every other match is kept as the fixed search found it. The
        uncertainty is the marginal of the whole graph (_marginal_covariances), computed only where the path
        covariance (one path: the looser, so its probability the lower) puts the reach beyond the largest window."""
        cfg = self.config
        path_cov = self._path_covariances(cur)
        loose = [f[0] for f in found if not self._window_covers(path_cov[f[0]])]
        # The path covariance bounds the marginal from above (one path's information of all the graph's): where it
        # says the largest window holds the reach, the marginal's probability is near one, and nothing is checked.
        marginal = dict(zip(loose, self._marginal_covariances(cur, loose))) if loose else {}
        kept, held = [], []
        for f in found:
            k0 = f[0]
            if k0 in marginal and self._window_probability(marginal[k0]) < 0.5:
                m = self._match_submap(k0 // cfg.submap_keyframes, nodes[k0], pts, cfg.loop_window_max_xy,
                                       cfg.loop_window_max_yaw)
                if m is None or math.hypot(*(compose(nodes[k0], m[0])[:2] - f[3][:2])) > cfg.loop_agreement:
                    self.loop_unvouched += 1
                else:
                    held.append((*f, k0 // cfg.submap_keyframes))
                continue
            kept.append(f)
        return kept, held

    def _likely_held(self, found: list, held: list, subs: np.ndarray, covs: np.ndarray) -> tuple[list, list]:
        """The second stage's verified matches `found` (searched in submaps `subs` under path covariances `covs`)
        split into those kept and those held for a second recognition (PlaceRecognition.corroborate), added to the
        first stage's `held`. A wider window holds more look-alikes, and there only the margin stood against them:
        a lone match whose window does not hold the gate's reach (_window_covers), searched only because it likely
        holds the true pose (loop_likely_windows), is held. Matches in two submaps at the attempt agree (else
        _verified_closures dropped them): a second recognition in another submap, kept. A held match that puts the
        robot elsewhere than the first stage's held ones cannot be right with them: all are dropped
        (loop_rejected_wide)."""
        n = self.config.submap_keyframes
        k0 = found[0][0]
        if len(found) > 1 or self._window_covers(covs[list(subs).index(k0 // n)]):
            return found, held
        lone = (*found[0], k0 // n)
        if any(math.hypot(*(h[3][:2] - lone[3][:2])) > self.config.loop_agreement for h in held):
            self.loop_rejected_wide += 1
            return [], []
        return [], held + [lone]

    def _marginal_covariances(self, cur: int, anchors: list[int]) -> np.ndarray:
        """Covariance (map frame) of keyframe cur's pose given each of the `anchors` keyframes', from the whole
        graph's information (PoseGraph.relative_covariances: the marginal of H⁻¹ at the current nodes, closures
        weighted as the last solve left them; one LDLᵀ of H, three column solves per keyframe), counted in
        marginal_calls."""
        self.marginal_calls += 1
        return self.graph.relative_covariances(np.r_[anchors, cur].astype(int))[:-1, -1]

    def _window_probability(self, cov: np.ndarray) -> float:
        """A lower bound on the probability that the largest window (loop_window_max_*) around the estimate holds
        the true pose, given its covariance `cov`: the disc inscribed in the window at the largest axis's sigma
        (chi-square, 2 dof), times the yaw interval's (normal), as if independent (place_recognition's
        window_probabilities for one)."""
        cfg = self.config
        return float(window_probabilities(cov[None], cfg.loop_window_max_xy, cfg.loop_window_max_yaw)[0])

    def _try_loop_closure(self) -> bool:
        cfg = self.config
        cur = len(self.graph.nodes) - 1
        if cur % cfg.loop_every or cur - self._last_loop_kf < cfg.loop_every:
            return False
        pts = self._match_points(self.keyframes[cur].points.astype(float))
        nodes = np.array(self.graph.nodes)
        radius = self._loop_radius(pts)
        # First stage: the submaps whose centre (or a keyframe) is within reach, nearest centre first, in the fixed
        # window (exhaustive search). Shortly after a closure the estimate is already corrected: a smaller window is
        # searched.
        recent = cur - self._last_loop_kf <= cfg.loop_recent
        subs, anchors = self._loop_candidates(cur, nodes, self.pose, radius)
        window = cfg.loop_recent_max_correction + 0.2 if recent else cfg.loop_window_xy
        self._loop_work = self._loop_work or bool(len(subs))
        found = self._verified_closures(cur, pts, [(s, a, window, cfg.loop_window_yaw, None)
                                                   for s, a in zip(subs, anchors)])
        wide = False
        held = []
        if found:
            found, held = self._vouched(cur, pts, nodes, found)
        if found == []:
            # Second stage, only where the first found nothing: the submaps the graph's path covariance says the
            # estimate may be beyond the fixed window of (or the reach from), in a window sized to it (branch and
            # bound, stricter margin, the path covariance's gate). Its work is the scan's extra: the solve and
            # prefetch keep the first stage's schedule, so where it accepts nothing the run is the fixed search's.
            subs, anchors, covs, windows = self._wide_loop_candidates(cur, nodes, self.pose, radius, recent)
            found = self._verified_closures(cur, pts, [(s, a, w[0], w[1], c)
                                                       for s, a, c, w in zip(subs, anchors, covs, windows)])
            wide = True
            if found and cfg.loop_likely_corroborate:
                found, held = self._likely_held(found, held, subs, covs)
        closures = [(cur, k0, rel, cov) for k0, rel, cov, _ in found or []]
        if held and not closures:
            closures = self.place.corroborate(cur, nodes, held)
        elif found == [] and cfg.place.enabled:
            # Third stage, only where both found nothing: global place recognition over the old submaps the path
            # covariance puts beyond the second stage's largest window (none on a certain chain: nothing runs).
            closures = self.place.attempt(self, cur, pts, nodes)
        if cfg.verify_reached or cfg.verify_reached_rematch:
            self._reached.append((cur, self._reachable_submaps(cur)))
        if not closures:
            return False
        floor = np.diag([cfg.edge_sigma_xy ** 2, cfg.edge_sigma_xy ** 2, cfg.edge_sigma_yaw ** 2])
        for j, k0, rel0, cov0 in closures:
            k, rel, cov = self._tie_to_support(k0, rel0, cov0, j)
            # The match's covariance is in the tie keyframe's frame; the edge's error in the scan's own.
            info = np.linalg.inv(edge_covariance(cov, rel[2]) + floor)
            self.add_loop_edge(k, j, rel, info)
        self.loop_closures += 1
        self.loop_closures_wide += int(wide and bool(found))  # the second stage's; the third counts its own
        self._last_loop_kf = cur
        # The solve and the map rebuild are spread over the next scans (bounded work each, keyed on scans, so runs
        # repeat); the scans keep matching in the frame they started in until the result is applied.
        if self._update is None:
            self.graph.start_solve()
            self._update = []
        else:  # the new edges join the next solve, begun when the one under way has been applied
            self._resolve = True
        return True

    def _advance_update(self, solve_steps: int | None = None, keyframes: int | None = None) -> None:
        """Advance the pose-graph update under way by a bounded amount: `solve_steps` Gauss-Newton steps while
        the solve runs; then a fresh matching map is built from the keyframes near the robot at their optimised
        poses, `keyframes` of them per call (by default the call's share, _rebuild_shares); then the result is
        applied at once: nodes, the robot's pose (it moves with its keyframe), and the new map (a running local
        map, see rebuild_map)."""
        g, cfg = self.graph, self.config
        if self._update is None:
            return
        if solve_steps is None:
            solve_steps = max(1, cfg.solve_work_per_scan // (len(g.nodes) + len(g.edges)))
        if g.solving:
            g.solve_steps(solve_steps)
            if not g.solving and cfg.loop_closure:
                self._prefetch_solved()
            return
        sol = g.solution
        n0 = len(sol)
        if not self._update:
            shift = np.hypot(*(sol[:, :2] - np.array(g.nodes[:n0])[:, :2]).T).max() if n0 else 0.0
            if shift <= cfg.rebuild_tolerance:
                self._apply_solution()
                return
            here = compose(sol[-1], relative(g.nodes[n0 - 1], self.pose))
            near = np.flatnonzero(np.hypot(sol[:, 0] - here[0], sol[:, 1] - here[1]) <= cfg.rebuild_radius)
            self._update = [self._grid.empty_like(), near.tolist(), set(near.tolist()), self._rebuild_shares(near)]
        grid, todo, near, shares = self._update
        keyframes = shares.pop(0) if keyframes is None else keyframes
        self._integrate_many(grid, sol[todo[:keyframes]], [self.keyframes[k] for k in todo[:keyframes]])
        del todo[:keyframes]
        if todo:
            return
        last = len(g.nodes) - 1
        # the map matched in until now, as seen from the last keyframe's node before the solve moves it
        held = self._held_view(last)
        self._apply_solution()
        # mapped while the update ran (a few keyframes), now moved with it
        self._integrate_many(grid, g.nodes[n0:], self.keyframes[n0:])
        near.update(range(n0, len(g.nodes)))
        if cfg.rebuild_check_offset is not None:
            self._held = None if self._rebuilt_agrees(grid, last) else held
            self.rebuilds_held += int(self._held is not None)
        self._replace_grid(grid)
        self._pending = [k for k in range(len(g.nodes)) if k not in near]
        self._graph_version += 1
        self.rebuilds += 1

    def _replace_grid(self, grid: OccupancyGrid) -> None:
        """Match in `grid` from now on. The old map's memory is let go one buffer a scan (`_retired`; a buffer
        someone else still holds, such as a held map's, stays): a large map's pages freed at once took 60-90 ms
        of one scan (freiburg-campus with SlamConfig.subcell_surfaces, docs/slam.md). What is left of the map
        replaced before goes now, so at most one old map waits."""
        self._retired = self._grid.buffers()
        self._grid = grid

    def _held_view(self, k: int) -> tuple[OccupancyGrid, np.ndarray, int]:
        """The map matched in now (the held one, else the matching map) and keyframe k's node pose in its frame."""
        if self._held is None:
            return self._grid, self.graph.nodes[k].copy(), k
        grid, anchor, j = self._held
        return grid, compose(anchor, relative(self.graph.nodes[j], self.graph.nodes[k])), k

    def _rebuild_shares(self, near: np.ndarray) -> list[int]:
        """How many of the keyframes `near` (in order) each scan of a map rebuild integrates: as many scans as
        rebuild_keyframes_per_scan a scan makes (so the rebuild ends on the same scan), the keyframes split among
        them so that the costliest scan costs least (ray_length plus rebuild_keyframe_cost_m a keyframe; the last
        scan also integrates the keyframes mapped since the solve began); with rebuild_share_budget_m, at least as
        many scans as the budget needs for their whole cost (at most one a keyframe)."""
        cfg = self.config
        if not len(near):
            return [0]  # nothing to integrate: applied on the first scan
        cost = np.array([self.keyframes[k].ray_length for k in near]) + cfg.rebuild_keyframe_cost_m
        later = sum(kf.ray_length + cfg.rebuild_keyframe_cost_m for kf in self.keyframes[len(self.graph.solution):])
        parts = -(-len(near) // cfg.rebuild_keyframes_per_scan)
        if cfg.rebuild_share_budget_m is not None:
            parts = min(len(near), max(parts, math.ceil((cost.sum() + later) / cfg.rebuild_share_budget_m)))
        return balanced_runs(cost, parts, later)

    def _apply_solution(self) -> None:
        """The ended solve becomes the graph; the robot's pose moves with the last keyframe; a solve queued by
        closures found meanwhile begins."""
        last = self.graph.nodes[-1].copy()
        self.graph.apply_solution()
        self._solutions += 1
        self.pose = compose(self.graph.nodes[-1], relative(last, self.pose))
        self._update = None
        if self._resolve:
            self._resolve = False
            self.graph.start_solve()
            self._update = []

    def finish(self) -> None:
        """Complete a pose-graph update still under way (trajectory, grid and consistency call it)."""
        while self._update is not None:
            self._advance_update(1 << 30, 1 << 30)

    def refine_closures(self, max_passes: int = 3) -> int:
        """Once, after the last scan: every closure the back end keeps re-matched on the optimised graph, then the
        graph solved again, pass after pass while a closure still moves (at most max_passes); returns the passes run.

        Online a closure is matched against its submap as the submap's keyframes stood when it was found (online
        poses, before the closures that came later) and tied to the keyframe its scan landed on most. Here the scan
        is matched again against a map centred on that tie keyframe: the keyframes within half a submap of it along
        the chain, at their optimised poses, none within loop_min_gap keyframes of the scan (not its own pass); by
        Gauss-Newton with the closure as found for a prior, as uncertain as its covariance plus the chain covariance
        across those keyframes (what the online drawing of them may have been off by). It must pass the checks a
        closure passes online (score, overlap, sigma) and stay within the matcher's chi-square gate of the closure
        it replaces (their covariances and that chain covariance summed), else the closure stays as it is; the new
        edge is tied to the map keyframe the scan lands on most, with the match's own covariance. The map the grid
        holds is rebuilt from the new nodes when it is next asked for (docs/slam.md, "Closures refined on the
        optimised graph")."""
        self.finish()
        if not self._loop_edges:
            return 0
        passes = 0
        for passes in range(1, max_passes + 1):
            moved = [self._refine_closure(e) for e in self._loop_edges]
            if not any(moved):
                break
            self.graph.optimize(10)
            self._solutions += 1
            self._graph_version += 1
        self._replace_grid(self._grid.empty_like())
        self._pending = list(range(len(self.graph.nodes)))
        return passes

    def _refine_closure(self, e: int, tol: float = 1e-3) -> bool:
        """Closure edge e re-matched on the optimised graph (refine_closures); True if it moved by more than tol
        (m, rad) or was re-tied."""
        cfg, g = self.config, self.graph
        if g.scales[e] < cfg.loop_reject_scale:  # switched off: not part of the map, so nothing to refine it on
            return False
        k, j, z, om = g.edges[e]
        half = cfg.submap_keyframes // 2
        near = [m for m in range(max(0, k - half), min(len(self.keyframes), k + half + 1))
                if abs(m - j) >= cfg.loop_min_gap]
        if k not in near:
            return False
        base = g.nodes[k]
        poses = [relative(base, g.nodes[m]) for m in near]
        grid = OccupancyGrid(cfg.resolution, surface_max_gap=cfg.surface_max_gap, **_surface_follow(cfg))
        self._integrate_many(grid, poses, [self.keyframes[m] for m in near])
        fields = grid.likelihood_fields(cfg.levels)
        pts = self._match_points(self.keyframes[j].points.astype(float))
        # The prior in keyframe k's frame: the scan moves the closure only as far as its fit to the optimised map
        # outweighs the closure's and the drawing's uncertainty, not along a corridor it cannot hold.
        c, s = math.cos(base[2]), math.sin(base[2])
        to_k = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        c, s = math.cos(z[2]), math.sin(z[2])
        from_j = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        drawing = to_k @ self._chain_covariance(near[0], near[-1]) @ to_k.T
        prior_info = np.linalg.inv(from_j @ np.linalg.inv(om) @ from_j.T + drawing)
        rel, _ = gauss_newton(fields, pts, z, cfg.matcher, prior=z, prior_info=prior_info)
        cov = self._loop_covariance(fields, pts, rel)
        if cov is None:
            return False
        hits = [transform_points(p, self.keyframes[m].points[self.keyframes[m].mapped].astype(float))
                for p, m in zip(poses, near)]
        n = supporting_keyframe(transform_points(rel, pts), hits, 2 * cfg.resolution)
        tie, z_new = near[n], relative(poses[n], rel)
        floor = np.diag([cfg.edge_sigma_xy ** 2, cfg.edge_sigma_xy ** 2, cfg.edge_sigma_yaw ** 2])
        info = np.linalg.inv(edge_covariance(edge_covariance(cov, poses[n][2]), z_new[2]) + floor)
        # Both as j's pose in the map frame, their covariances there (each edge's is in j's frame), plus the drawing's.
        was, now = compose(g.nodes[k], z), compose(g.nodes[tie], z_new)
        c, s = math.cos(now[2]), math.sin(now[2])
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        cov_both = rot @ (np.linalg.inv(om) + np.linalg.inv(info)) @ rot.T + self._chain_covariance(near[0], near[-1])
        if mahalanobis2(now - was, cov_both) > cfg.matcher.gate_chi2:
            return False
        d = relative(compose(g.nodes[tie], z_new), compose(g.nodes[k], z))
        g.replace_edge(e, tie, z_new, info)
        return tie != k or max(abs(d[0]), abs(d[1]), abs(wrap(d[2]))) > tol

    def refine_final_submaps(self) -> int:
        """SlamConfig.final_submap_nodes, once after the last scan: returns the scan-to-map edges added.

        The keyframes in groups of submap_keyframes consecutive ones. Per group a map of other passes: the
        FINAL_MAP_KEYFRAMES keyframes nearest the group's centre (within rebuild_radius), each at least loop_min_gap
        from every keyframe of the group, drawn at their solved poses in the frame of the group's middle keyframe c.
        The map is a node M of its own (at first at c's pose), tied to each keyframe m it is drawn from by an edge
        with the drawn relative pose and, for information, the inverse of the covariance of m's pose relative to the
        mean of the map's keyframes (drawing_covariances of the graph's PoseGraph.relative_covariances among them,
        times DRAWING_VARIANCE_FACTOR: how far the solved graph may have drawn m off against the rest of the map; plus
        the edge floor): the map's frame is their information-weighted mean, not one keyframe's, and a keyframe the
        graph places loosely against the others is held loosely. Each group keyframe's scan is matched in the map by
        Gauss-Newton from its solved pose; one that passes the loop checks
        (score, overlap, sigma: _loop_covariance) adds a robust (DCS) edge M -> keyframe with the scan's covariance.
        The solve runs on a copy of the graph with these nodes and edges (self.final_graph), and the keyframes' nodes
        and the edges' DCS scales are taken from it: the map nodes appear in neither the trajectory nor the map,
        which is rebuilt from the new nodes when next asked for (docs/slam.md, "A final refinement against map
        nodes of their own")."""
        self.finish()
        cfg, g = self.config, self.graph
        n = len(self.keyframes)
        nodes = np.array(g.nodes[:n])
        final = copy.deepcopy(g)
        floor = np.diag([cfg.edge_sigma_xy ** 2, cfg.edge_sigma_xy ** 2, cfg.edge_sigma_yaw ** 2])
        added = []
        for a in range(0, n, cfg.submap_keyframes):
            b = min(n, a + cfg.submap_keyframes) - 1
            centre = nodes[a:b + 1, :2].mean(axis=0)
            far = np.r_[0:max(0, a - cfg.loop_min_gap + 1), b + cfg.loop_min_gap:n].astype(int)
            dist = np.hypot(*(nodes[far, :2] - centre).T)
            order = np.argsort(dist, kind="stable")
            near = np.sort(far[order[dist[order] <= cfg.rebuild_radius][:FINAL_MAP_KEYFRAMES]])
            if not len(near):
                continue
            c = (a + b) // 2
            rel_cov = DRAWING_VARIANCE_FACTOR * drawing_covariances(g.relative_covariances(near))
            if not np.all(np.isfinite(rel_cov)):
                continue
            poses = [relative(nodes[c], nodes[m]) for m in near]
            grid = OccupancyGrid(cfg.resolution, surface_max_gap=cfg.surface_max_gap, **_surface_follow(cfg))
            self._integrate_many(grid, poses, [self.keyframes[m] for m in near])
            fields = grid.likelihood_fields(cfg.levels)
            edges = []
            for k in range(a, b + 1):
                pts = self._match_points(self.keyframes[k].points.astype(float))
                rel, _ = gauss_newton(fields, pts, relative(nodes[c], nodes[k]), cfg.matcher)
                cov = self._loop_covariance(fields, pts, rel)
                if cov is not None:
                    edges.append((k, rel, np.linalg.inv(edge_covariance(cov, rel[2]) + floor)))
            if not edges:
                continue
            node = final.add_node(nodes[c])
            for m, z, cm in zip(near, poses, rel_cov):
                final.add_edge(node, int(m), z, np.linalg.inv(edge_covariance(cm, nodes[m, 2]) + floor))
            added += [final.add_edge(node, k, z, info, robust=True) for k, z, info in edges]
        self.final_graph, self.final_map_edges = final, len(added)
        if not added:
            return 0
        final.optimize(10)
        self.final_map_edges_kept = int(np.sum(final.scales[added] >= cfg.loop_reject_scale))
        g.nodes = [p.copy() for p in final.nodes[:len(g.nodes)]]
        g.scales = final.scales[:len(g.edges)].copy()
        self._solutions += 1
        self._graph_version += 1
        self._replace_grid(self._grid.empty_like())
        self._pending = list(range(len(g.nodes)))
        return len(added)
