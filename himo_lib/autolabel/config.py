"""Auto-labeller settings: :class:`AutoLabelConfig` and the ``av2`` / ``scania`` / ``highway`` presets.

Every constant of the reference auto-labeller (reference-method.md §3, OpenSceneFlow
``process.py`` and ``src/autolabel.py``) is a field, so a labelled file records exactly what made
it (``write_labeled_scene`` stores :meth:`AutoLabelConfig.to_json` in the file).

Presets:

* ``av2`` — the reference's urban values: NND τ_d = 0.14 m per 0.1 s, seflowpp_auto with
  τ1 = 0.05, τ2 = 0.30. The default label function is ``seflowpp_auto``, as in the OpenSceneFlow
  README's SeFlow++ command. (HiMo's own AV2 training script, ``assets/slurm/ssl-train-av2.sh``,
  used ``seflow_auto`` — pass ``label_fn="seflow_auto"`` / ``--label-fn seflow_auto`` to
  reproduce that.)
* ``scania`` — the reference's highway-truck values: τ_d = 0.32 m, τ1 = 0.01, τ2 = 0.05
  (``ssl-train-scania.sh`` uses ``seflowpp_auto``).
* ``highway`` — our simulated highway scenes (both rigs; :func:`himo_lib.sim.simulate` sets
  ``eval_preset="highway"``): the Scania values, since the simulator reproduces that regime.

The presets differ only in τ_d, τ1/τ2 and the fallback sensor height; DUFOMap and HDBSCAN
settings are the reference's everywhere.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields, replace
from typing import TYPE_CHECKING, Optional

from ..errors import ConfigError

if TYPE_CHECKING:  # pragma: no cover
    from ..types import Scene

__all__ = ["AutoLabelConfig", "AUTOLABEL_PRESETS", "LABEL_FUNCTIONS", "get_autolabel_preset",
           "REFERENCE_PERIOD_S", "DEFAULT_WINDOW_FRAMES"]

#: The reference labels 10 Hz logs; NND distances are "per 0.1 s" there.
REFERENCE_PERIOD_S = 0.1

#: Label functions of the reference's ``src/autolabel.py`` that we implement.
LABEL_FUNCTIONS = ("seflow_auto", "seflowpp_auto")

#: Default sliding window: 160 frames covers a whole AV2 log (≈157 sweeps at 10 Hz), so on AV2
#: logs the result is the reference's one-map-per-log labelling exactly (one window).
DEFAULT_WINDOW_FRAMES = 160


@dataclass(frozen=True)
class AutoLabelConfig:
    """All settings of the SeFlow++ auto-labeller (reference-method.md §3.1–3.2).

    DUFOMap (PyPI ``dufomap``, reference values):
        dufo_resolution_m: voxel size, 0.15 m (original SeFlow 0.2 m, DUFOMap paper 0.1 m).
        dufo_d_s_m: hit inflation distance d_s, 0.2 m.
        dufo_d_p: unknown inflation d_p, 1 (voxels).
        dufo_hit_extension: True.
        dufo_ray_passthrough_hits: False (a ray may not pass through a hit voxel).
        dufo_cluster_depth, dufo_cluster_min_points, dufo_cluster_max_dist_m: ``setCluster(0, 20,
            0.2)``; depth 0 = the leaf level (the map resolution).
        dufo_propagate, dufo_cluster: ``oncePropagateCluster(if_cluster=True, if_propagate=True)``.
        dufo_min_range_m, dufo_max_range_m: only points whose range from their LiDAR is in this
            open interval, (2, 50) m, are integrated; every point is segmented.
        dufo_num_threads: DUFOMap's thread count (0 = all cores). Integration and segmentation
            are order-independent set operations, so the labels do not depend on it (tested).
        fallback_sensor_height_m: when the scene does not record ``lidar_origins_m``, every
            LiDAR's ray origin is taken as the ego origin lifted by this height (see
            :func:`himo_lib.autolabel.dufo.sensor_origins`).
        window_frames: DUFOMap sliding window W in frames (see :mod:`himo_lib.autolabel.dufo`);
            a scene of at most W frames is labelled with one map, as the reference does.

    HDBSCAN (PyPI ``hdbscan``, the reference's implementation):
        cluster_min_size, cluster_epsilon_m, cluster_alpha: ``cluster`` = HDBSCAN(20, ε 0.7,
            α 1.1) on every non-ground point of a frame.
        dufocluster_min_size, dufocluster_epsilon_m: ``dufocluster`` = HDBSCAN(20, ε 0.7) on the
            ``dufo == 1`` points of frames with at least ``dufocluster_min_points`` (20) of them.
        hdbscan_jobs: ``core_dist_n_jobs`` of hdbscan. Fixed (1) on purpose: hdbscan's labels
            differ slightly with the job count (measured: 4.6 % of ids renumbered at 1 vs 4
            jobs), and the labels must be byte-identical wherever they are computed.

    NND (reference ``run_nnd``; a KD-tree instead of the CUDA Chamfer kernel):
        nnd_tau_m: τ_d, metres per ``REFERENCE_PERIOD_S`` (0.14 av2, 0.32 scania/highway).
        nnd_max_m: upper cut, 4.4 m per 0.1 s (160 km/h).
        nnd_scale_tau: scale τ_d by period / 0.1 s. Default False: τ_d sits just above the
            nearest-neighbour distance of *static* surfaces between two sweeps, which depends on
            the point spacing, not on time; scaling it down at higher rates would flag static
            points. At 10 Hz (every reference dataset) the choice makes no difference.
        nnd_scale_max: scale the upper cut by period / 0.1 s. Default True: 4.4 m is a speed
            bound (160 km/h over one period).

    Label function (reference ``src/autolabel.py``):
        label_fn: ``"seflowpp_auto"`` or ``"seflow_auto"``.
        tau1, tau2: seflowpp_auto thresholds (paper Eq. 5).

    Attributes:
        name: preset name, recorded with the labels.
    """

    name: str = "av2"
    # DUFOMap
    dufo_resolution_m: float = 0.15
    dufo_d_s_m: float = 0.2
    dufo_d_p: int = 1
    dufo_hit_extension: bool = True
    dufo_ray_passthrough_hits: bool = False
    dufo_cluster_depth: int = 0
    dufo_cluster_min_points: int = 20
    dufo_cluster_max_dist_m: float = 0.2
    dufo_propagate: bool = True
    dufo_cluster: bool = True
    dufo_min_range_m: float = 2.0
    dufo_max_range_m: float = 50.0
    dufo_num_threads: int = 0
    fallback_sensor_height_m: float = 1.7
    window_frames: int = DEFAULT_WINDOW_FRAMES
    # HDBSCAN
    cluster_min_size: int = 20
    cluster_epsilon_m: float = 0.7
    cluster_alpha: float = 1.1
    dufocluster_min_size: int = 20
    dufocluster_epsilon_m: float = 0.7
    dufocluster_min_points: int = 20
    hdbscan_jobs: int = 1
    # NND
    nnd_tau_m: float = 0.14
    nnd_max_m: float = 4.4
    nnd_scale_tau: bool = False
    nnd_scale_max: bool = True
    # label function
    label_fn: str = "seflowpp_auto"
    tau1: float = 0.05
    tau2: float = 0.30

    def __post_init__(self) -> None:
        if self.label_fn not in LABEL_FUNCTIONS:
            raise ConfigError(f"label_fn: unknown label function {self.label_fn!r}; choose one of "
                              f"{', '.join(LABEL_FUNCTIONS)}")
        pos = ("dufo_resolution_m", "dufo_max_range_m", "cluster_epsilon_m", "cluster_alpha",
               "dufocluster_epsilon_m", "nnd_max_m")
        nonneg = ("dufo_d_s_m", "dufo_min_range_m", "dufo_cluster_max_dist_m", "nnd_tau_m",
                  "tau1", "tau2", "fallback_sensor_height_m")
        for name in pos + nonneg:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v < 0 or (name in pos and v == 0):
                raise ConfigError(f"{name}: {v!r} must be a finite number "
                                  f"{'> 0' if name in pos else '>= 0'}")
        ints = {"dufo_d_p": 0, "dufo_cluster_depth": 0, "dufo_cluster_min_points": 1,
                "dufo_num_threads": 0, "window_frames": 1, "cluster_min_size": 2,
                "dufocluster_min_size": 2, "dufocluster_min_points": 2, "hdbscan_jobs": 1}
        for name, lo in ints.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ConfigError(f"{name}: {v!r} must be an integer >= {lo}")
        if self.dufo_min_range_m >= self.dufo_max_range_m:
            raise ConfigError(f"dufo_min_range_m: {self.dufo_min_range_m} must be below "
                              f"dufo_max_range_m {self.dufo_max_range_m}")
        if self.nnd_tau_m >= self.nnd_max_m:
            raise ConfigError(f"nnd_tau_m: {self.nnd_tau_m} must be below nnd_max_m {self.nnd_max_m}")
        if self.tau1 > 1 or self.tau2 > 1:
            raise ConfigError(f"tau1/tau2: {self.tau1}/{self.tau2} are fractions of a cluster, in [0, 1]")

    def with_(self, **changes) -> "AutoLabelConfig":
        """A copy with the given fields replaced; ``None`` values are ignored (CLI defaults)."""
        known = {f.name for f in fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise ConfigError(f"unknown auto-label option(s) {unknown}; valid: {sorted(known)}")
        return replace(self, **{k: v for k, v in changes.items() if v is not None})

    def nnd_thresholds(self, sensor_period_s: float) -> tuple[float, float]:
        """(τ_d, upper cut) in metres for a sensor of this period (see the class docstring)."""
        scale = float(sensor_period_s) / REFERENCE_PERIOD_S
        tau = self.nnd_tau_m * (scale if self.nnd_scale_tau else 1.0)
        top = self.nnd_max_m * (scale if self.nnd_scale_max else 1.0)
        return tau, top

    def to_json(self) -> str:
        """The config as a compact JSON object (stored in labelled files)."""
        return json.dumps(asdict(self), sort_keys=True, separators=(",", ":"))

    @classmethod
    def from_json(cls, text: str) -> "AutoLabelConfig":
        try:
            vals = json.loads(text)
        except ValueError as exc:
            raise ConfigError(f"autolabel_config: not JSON ({exc})") from exc
        if not isinstance(vals, dict):
            raise ConfigError("autolabel_config: expected a JSON object")
        return cls().with_(**vals)


AUTOLABEL_PRESETS: dict[str, AutoLabelConfig] = {
    "av2": AutoLabelConfig(),
    "scania": AutoLabelConfig(name="scania", nnd_tau_m=0.32, tau1=0.01, tau2=0.05,
                              fallback_sensor_height_m=2.5),
    "highway": AutoLabelConfig(name="highway", nnd_tau_m=0.32, tau1=0.01, tau2=0.05,
                               fallback_sensor_height_m=2.0),
}

#: Simulator / reader ``rig`` attribute → preset, when a scene has no ``eval_preset``.
_RIG_PRESETS = {"av2": "av2", "truck": "scania", "scania": "scania", "highway": "highway"}


def get_autolabel_preset(name: Optional[str], scene: Optional["Scene"] = None) -> AutoLabelConfig:
    """The preset ``name``; with ``name=None`` the scene's ``eval_preset`` attribute, else its
    ``rig`` (``truck`` → ``scania``; an unknown rig is ignored), else ``av2``.

    Raises:
        ConfigError: an unknown name (naming where it came from: the argument or the scene's
            attribute).
    """
    where = "preset"
    if name is None and scene is not None:
        if scene.attrs.get("eval_preset") is not None:
            name, where = scene.attrs["eval_preset"], "scene attribute eval_preset"
        else:  # the rig is provenance, not a preset claim: an unknown rig falls back to av2
            name = _RIG_PRESETS.get(str(scene.attrs.get("rig")))
    name = "av2" if name is None else name
    if not isinstance(name, str) or name not in AUTOLABEL_PRESETS:
        raise ConfigError(f"{where}: unknown auto-label preset {name!r}; choose one of "
                          f"{', '.join(AUTOLABEL_PRESETS)}")
    return AUTOLABEL_PRESETS[name]
