"""Rolling-shutter multi-LiDAR simulator (highway and city) for tests and demos (paper Sec. III).

>>> from himo_lib.sim import simulate, RIGS
>>> scene = simulate("av2", frames=3, seed=1)                      # doctest: +SKIP
>>> city = simulate("truck", frames=3, seed=1, scenario="urban")   # doctest: +SKIP

Modules: :mod:`.rigs` (LiDAR presets), :mod:`.trajectory` (ego motion), :mod:`.traffic` (boxes
with CTRV motion, the highway road, its structures and vehicles), :mod:`.urban` (the city grid,
its structures, parked cars and road users), :mod:`.raycast` (ray casting), :mod:`.simulate`
(frames and GT).
"""

from .rigs import RIGS, LidarSpec, RigSpec
from .simulate import SCENARIOS, SimOptions, World, build_world, eval_preset_for, render_frame, simulate

__all__ = ["simulate", "RIGS", "LidarSpec", "RigSpec", "SimOptions", "World", "build_world",
           "render_frame", "SCENARIOS", "eval_preset_for"]
