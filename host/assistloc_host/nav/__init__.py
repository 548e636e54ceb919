"""Navigation: waypoint controllers, differential-drive conversion, global planning and the Navigator."""
