"""The robot agent: a functional core (`core.RobotAgent`) and the I/O shells that feed it."""
