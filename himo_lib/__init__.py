"""himo_lib: HiMo non-ego motion compensation for LiDAR point clouds (the science, importable alone).

Data flows one way: files → frames (:mod:`himo_lib.types`) → flow (:mod:`himo_lib.estimators`) →
compensation (:mod:`himo_lib.compensation`) → metrics / results (:mod:`himo_lib.metrics`).
"""

from .errors import ConfigError, FormatError, HimoError, InputError
from .types import Frame, FrameGT, FrameResult, Scene, SceneResult

__all__ = ["ConfigError", "FormatError", "HimoError", "InputError",
           "Frame", "FrameGT", "FrameResult", "Scene", "SceneResult", "__version__"]
__version__ = "0.2.0"
