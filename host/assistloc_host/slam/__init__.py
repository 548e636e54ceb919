"""Occupancy-grid SLAM for the lead robot: scan matching, keyframes and loop closure, map files."""
