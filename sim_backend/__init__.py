"""pymunk worlds that implement the driver contracts: the rod, string, string_floor and cloth scenes.

``sim_backend.scenes.make_world`` builds a world (imports pymunk and OpenCV); the clock ``sim.clock``
names comes from ``daemon.assembly.make_clock``. See docs/simulation.md.
"""
