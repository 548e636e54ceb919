"""Simulator: 2-D worlds, robots with every sensor, scenarios, emulated RPLidar and the lockstep runner.

    from assistloc_host.sim.runner import Simulation
    sim = Simulation.from_name("thesis-maze")
"""
