"""pymunk worlds that implement the driver contracts: the rod, string, string_floor and cloth scenes.

``sim_backend.scenes.make_world`` builds a world (imports pymunk and OpenCV); ``make_clock`` (light) builds
the clock ``sim.clock`` names. See docs/simulation.md.
"""
from sim_backend.clocks import make_clock

__all__ = ["make_clock"]
