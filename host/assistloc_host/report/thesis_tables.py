"""The thesis' results (Tables 8.1 and 8.2, metres) that every run is printed beside."""

from __future__ import annotations

from assistloc_host.report.metrics import TrackMetrics

# Estimator variants, in table order: key -> label.
VARIANTS = {
    "odom_mag": "odometry + magnetometer",
    "odom_mag_got": "odometry + GoT + magnetometer",
    "odom_mag_patched": "odometry + patched GoT + magnetometer",
    "odom_mag_ranges": "odometry + GoT ranges + magnetometer",
    "odom_mag_ranges_wheel_errors": "odometry + GoT ranges + magnetometer, wheel errors as states",
    "odom_mag_ranges_assisted": "odometry + assisted ranges + magnetometer",
    "odom_mag_ranges_fast_bias": "odometry + GoT ranges (fast bias) + magnetometer",
    "slam": "SLAM alone",
    "slam_fused": "(odometry + GoT + magnetometer) + SLAM",
    "got_raw": "GoT raw",
    "got_patched": "GoT patched",
}

# Table 8.1 (simulation): variant -> role -> (loop err x, y, std x, y); missing = n/a.
TABLE_8_1 = {
    "odom_mag": {"lead": (0.04, 0.02, 0.05, 0.12), "client": (6.1, 7.4, 4.88, 5.0)},
    "odom_mag_got": {"lead": (0.08, 0.04, 0.04, 0.02), "client": (0.0, 16.0, 4.2, 6.8)},
    "odom_mag_patched": {"client": (1.48, 16.6, 4.0, 6.9)},
    "slam": {"lead": (2.0, 1.9, 1.58, 1.52)},
    "slam_fused": {"lead": (0.13, 0.02, 0.04, 0.02)},
    "got_raw": {"lead": (0.04, 0.21, 1.19, 0.85), "client": (0.04, 0.45, 1.58, 1.46)},
    "got_patched": {"lead": (0.04, 0.04, 0.06, 0.03), "client": (0.04, 0.21, 1.48, 1.10)},
}

# Table 8.2 (AAU lab, lead, 1st run).
TABLE_8_2 = {
    "odom_mag": {"lead": (0.22, 0.31, 0.61, 0.5)},
    "odom_mag_got": {"lead": (0.014, 0.014, 0.68, 0.58)},
    "odom_mag_patched": {"lead": (0.15, 0.64, 0.63, 0.54)},
    "slam": {"lead": (0.3, 0.34, 0.70, 0.55)},
    "slam_fused": {"lead": (0.04, 0.035, 0.67, 0.56)},
    "got_raw": {"lead": (0.25, 0.25, 0.92, 0.74)},
    "got_patched": {"lead": (0.115, 0.25, 0.62, 0.52)},
}


def _pair(a: float, b: float) -> str:
    return f"{a:6.3f}, {b:6.3f}"


def format_table(title: str, results: dict[str, dict[str, TrackMetrics]], roles: dict[str, str],
                 thesis: dict) -> str:
    """results: robot id -> variant -> metrics; roles: robot id -> lead | client. One row per robot and
    variant, ours beside the thesis' figures for that role."""
    w = max(len(label) for label in VARIANTS.values())
    head = f"{'robot':7} {'estimator':{w}} {'loop err x, y':>16} {'std x, y':>16} {'RMSE':>7}   thesis loop / std"
    lines = [title, head, "-" * len(head)]
    for rid in results:
        for key, label in VARIANTS.items():
            m = results[rid].get(key)
            if m is None:
                continue
            ref = thesis.get(key, {}).get(roles[rid])
            ref_s = f"{ref[0]:.2f}, {ref[1]:.2f} / {ref[2]:.2f}, {ref[3]:.2f}" if ref else "n/a"
            lines.append(f"{rid:7} {label:{w}} {_pair(m.loop_err_x, m.loop_err_y):>16} "
                         f"{_pair(m.std_x, m.std_y):>16} {m.rmse:7.3f}   {ref_s}")
    return "\n".join(lines)
