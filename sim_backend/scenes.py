"""The table of scenes and ``make_world``: the one way to build a simulated world."""
from __future__ import annotations

from typing import Optional

from drivers.errors import ConfigError
from sim_backend.config import SimConfig
from sim_backend.cloth import ClothWorld
from sim_backend.rod import RodWorld
from sim_backend.string import StringFloorWorld, StringWorld
from sim_backend.world import SimWorld

# scene name -> SimWorld subclass; sim_backend.config.SCENES lists the same names (a test checks it).
SCENE_BUILDERS: dict[str, type[SimWorld]] = {
    "rod": RodWorld,
    "string": StringWorld,
    "string_floor": StringFloorWorld,
    "cloth": ClothWorld,
}


def make_world(sim: SimConfig, clock, current_limit_a: Optional[float] = None) -> SimWorld:
    """The world of ``sim.scene``, seeded by ``sim.seed``, at the clock's present time.

    current_limit_a: the motors' Current Limit (motors.current_limit_a); None keeps the XM430 default.
    """
    try:
        builder = SCENE_BUILDERS[sim.scene]
    except KeyError:
        raise ConfigError("sim.scene", f"no world for {sim.scene!r}; built: {sorted(SCENE_BUILDERS)}") from None
    return builder(sim, clock, current_limit_a)
