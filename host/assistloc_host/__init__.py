"""assistloc host agent: serial link, lidar, localization, SLAM, fingerprinting, fleet, navigation."""

__version__ = "0.1.0"
