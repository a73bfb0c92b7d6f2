"""Rolling-shutter multi-LiDAR highway simulator for tests and demos (paper Sec. III).

>>> from himo_lib.sim import simulate, RIGS
>>> scene = simulate("av2", frames=3, seed=1)          # doctest: +SKIP

Modules: :mod:`.rigs` (LiDAR presets), :mod:`.trajectory` (ego motion), :mod:`.traffic` (road,
static structures, vehicles), :mod:`.raycast` (ray casting), :mod:`.simulate` (frames and GT).
"""

from .rigs import RIGS, LidarSpec, RigSpec
from .simulate import SimOptions, World, build_world, render_frame, simulate

__all__ = ["simulate", "RIGS", "LidarSpec", "RigSpec", "SimOptions", "World", "build_world",
           "render_frame"]
