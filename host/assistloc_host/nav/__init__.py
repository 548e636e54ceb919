"""Navigation: waypoint controllers, differential-drive conversion, global planning and the Navigator."""

from .costmap import Costmap
from .diff_drive import DiffDrive
from .go_to_point import GoToPoint
from .navigator import NavigatorConfig, NavProgress, Navigator
from .occupancy import MapFormatError, OccupancyMap
from .planner import GlobalPlanner, NoPathError
from .pure_pursuit import PurePursuit, PurePursuitLimits
from .safety import SafetyMonitor

__all__ = ["Costmap", "DiffDrive", "GlobalPlanner", "GoToPoint", "MapFormatError", "NavProgress", "Navigator",
           "NavigatorConfig", "NoPathError", "OccupancyMap", "PurePursuit", "PurePursuitLimits", "SafetyMonitor"]
