"""``[sim]``: which simulated world, its seed and clock."""
from __future__ import annotations

from dataclasses import dataclass

from drivers.config import require

SCENES = ("rod", "string", "string_floor", "cloth")
CLOCKS = ("realtime", "lockstep")


@dataclass(frozen=True)
class SimConfig:
    """scene: rod, string, string_floor or cloth. seed: all randomness of the world (noise, initial jitter).
    clock: realtime (the world advances with the wall clock) or lockstep (virtual time, as fast as possible).
    physics_hz: physics substep rate. sensor_latency_s: delay of the simulated motor readings.
    camera_noise: standard deviation of the per-pixel lighting noise, in grey levels.
    """

    scene: str = "rod"
    seed: int = 0
    clock: str = "realtime"
    physics_hz: int = 600
    sensor_latency_s: float = 0.0
    camera_noise: float = 6.0

    def __post_init__(self):
        require(self.scene in SCENES, "scene", f"one of {', '.join(SCENES)}")
        require(self.clock in CLOCKS, "clock", f"one of {', '.join(CLOCKS)}")
        require(0 <= self.seed < 2 ** 32, "seed", "must be in 0..2^32-1")
        require(60 <= self.physics_hz <= 10_000, "physics_hz", "must be in 60..10000")
        require(0 <= self.sensor_latency_s <= 0.1, "sensor_latency_s", "must be in 0..0.1 s")
        require(0 <= self.camera_noise <= 50, "camera_noise", "must be in 0..50 grey levels")
