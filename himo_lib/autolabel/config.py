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
           "REFERENCE_PERIOD_S", "DEFAULT_WINDOW_FRAMES", "REFERENCE_VALUES"]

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
        dufo_num_threads: DUFOMap's thread count (0 = all cores). Default 1: multi-threaded
            DUFOMap (dufomap 1.1.1) is *not* deterministic, measured 5-26 of ~100k ``dufo``
            labels of a 5-frame simulated scene differing from run to run and from process to
            process with 0; with 1 the bytes repeat (tested). The reference ran 12 threads.
        dufo_origin_slices: rolling-shutter ray origins. 0 (the reference): every ray of a
            LiDAR starts at its mount at the sweep's reference pose, although the ego drives up
            to 2.5 m (highway, 25 m/s) during the sweep. S ≥ 1: the sweep is cut into S time
            slices by ``lidar_dt_s`` and each slice's rays start at the mount's position at the
            slice's mean firing time (the ego pose interpolated towards the next frame's; see
            :func:`himo_lib.autolabel.dufo.sweep_ego_motion`). Default 8 (origins within
            25 m/s · 0.1 s / 16 ≈ 0.16 m, about a voxel): measured (15-frame scenes, other
            deviations on) urban truck seed 1 ``label`` precision 0.946 → 0.997 (``dufo``
            0.880 → 0.905: the turning truck's trailer LiDARs, 17 m behind the cab, carved free
            space through parked cars from the wrong place), everything else within ±0.001
            (highway truck seed 0 recall 0.913 → 0.913 reference rule). Cost: S ``run`` calls
            per LiDAR instead of one, the same points.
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

    Deviations from the reference (:mod:`himo_lib.autolabel.temporal`; ``seflowpp_auto`` only,
    except noise inheritance). Each is an option; :meth:`reference_equivalent` switches them all
    off (:data:`REFERENCE_VALUES`) and then the labels are the reference's. The defaults were
    chosen on the simulator (exploration on 15-frame scenes, seeds 0 and 1, label precision /
    recall within 35 m over all frames; the final figures, reference vs default, are the
    benchmark's: ``benchmarks/autolabel.py``, ``docs/autolabel-results.md``).

        blind_nnd_ratio: the **blind rule**, 0 = off. DUFOMap can only call a voxel dynamic
            where one sweep's rays pass within about a voxel of each other (``dufo_d_p = 1``
            erodes every free region next to space that sweep did not observe; checked on
            constructed clouds: rays 1.5 voxels apart carve nothing, however many sweeps); a
            LiDAR with 1.45° between beams (the truck rig's Ouster-like units) carves nothing
            beyond ~6 m at 0.15 m voxels, so the reference rule (which needs ``r_dufo > τ1``)
            never fires there: urban truck ``dufo`` recall 0.44, ``label`` 0.62. A cluster is
            *blind* when at most ``blind_max_seen`` (0.1) of its points have free space carved
            ``blind_probe_m`` (0.6 m) in front of them towards their LiDAR (the DUFOMap map is
            queried there); a blind cluster within ``blind_max_range_m`` (35 m, centroid, xy)
            whose points move by NND for more than ``blind_nnd_ratio`` of them, and that is a
            blind candidate again near the same place in the previous or next frame
            (``blind_persist_m`` 1.0 m, more than ``blind_persist_fraction`` 0.3 of its points),
            is dynamic. NND here is ``d ≥ max(blind_nnd_tau_m, blind_spacing_factor · gap)``
            with τ = 0.32 m per 0.1 s (the Scania τ_d, whatever the preset) and gap = the other
            sweep's distance to its ``blind_spacing_k``-th (3rd) neighbour at the match (a
            sparse sweep samples a static surface elsewhere each time). Measured (15 frames,
            all frames, the other deviations on): urban truck seed 0 recall 0.847 without the
            rule → 0.924 with ratio 0.2; seed 1 0.860 (ratio 0.2) → 0.952 (ratio 0.1) at the
            same precision 0.946, highway truck seed 1 0.945 → 0.983 (precision 0.993 →
            0.977), av2 rig unchanged (it sees its movers). The guards keep static structures
            out: without the range limit highway av2's all-range precision fell 0.999 → 0.961
            (far guard rails); without the spacing term highway truck gained ~500 more static
            points within 35 m; without persistence a sparse 0.3-column test scene had 2.6 % of
            its static structures labelled (0.6 % with it). Default 0.1.
        blind_nnd_tau_m, blind_max_seen, blind_probe_m, blind_max_range_m,
        blind_spacing_factor, blind_spacing_k, blind_persist_m, blind_persist_fraction: the blind
            rule's settings above (``blind_spacing_factor`` 0 = the fixed τ alone,
            ``blind_persist_m`` 0 = no persistence test).
        temporal_votes_blind: let the blind rule's clusters vote in the temporal vote too.
            Default False: measured +0.003 recall (urban truck seed 1), and it would carry a
            blind-rule mistake through the sequence.
        temporal_radius_m: the **temporal cluster vote**, 0 = off: a cluster the reference rule
            left static becomes dynamic when more than ``temporal_min_vote`` (0.5) of its
            ``temporal_min_matched`` (≥ 10) points that find a clustered point of frame i ± 1
            within this radius (after the ego motion) find a dynamic one, and its own
            ``max(r_dufo, r_nnd) > temporal_min_ratio``. It recovers the sequence ends (where
            DUFOMap never saw a position empty: a lorry alongside a truck is ``dufo``-blind in
            the first frames) and objects NND misses (sliding along their own side). Only the
            reference rule's (and the vote's own) decisions vote, never the blind rule's.
            Measured (seed 0, 15 frames, all frames): highway truck recall 0.913 → 0.950 (vote
            alone, r = 0.3; 0.5 and 1.0 m give the same), urban truck 0.726 → 0.924 and urban av2
            0.966 → 0.984 (with the blind rule, ratio 0.2); ``temporal_min_ratio`` 0.05 let
            static structures merged into a moving car's cluster in some frames carry the label
            into the others (urban av2 precision 0.895, recall 0.994), 0.1 keeps 0.931 (0.958
            without the vote: the vote costs urban av2 2.7 points of precision, mostly slow
            movers and merged clusters). Default 0.3 m.
        temporal_min_matched, temporal_min_vote, temporal_min_ratio: the vote's settings.
        noise_inherit_m: HDBSCAN noise points (non-ground, ``cluster == 0``) take the label of
            the nearest clustered point within this distance; 0 = off. Recovers ~0.1-0.3 % of
            the dynamic points (what HDBSCAN leaves as noise on a moving object), cost one
            KD-tree per frame. Default 0.3 m.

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
    dufo_num_threads: int = 1
    fallback_sensor_height_m: float = 1.7
    dufo_origin_slices: int = 8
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
    # deviations from the reference (himo_lib.autolabel.temporal); 0 = off, the reference
    temporal_radius_m: float = 0.3
    temporal_min_matched: int = 10
    temporal_min_vote: float = 0.5
    temporal_min_ratio: float = 0.1
    temporal_votes_blind: bool = False
    noise_inherit_m: float = 0.3
    blind_nnd_ratio: float = 0.1
    blind_nnd_tau_m: float = 0.32
    blind_max_seen: float = 0.1
    blind_probe_m: float = 0.6
    blind_max_range_m: float = 35.0
    blind_spacing_factor: float = 1.0
    blind_spacing_k: int = 3
    blind_persist_m: float = 1.0
    blind_persist_fraction: float = 0.3

    def __post_init__(self) -> None:
        if self.label_fn not in LABEL_FUNCTIONS:
            raise ConfigError(f"label_fn: unknown label function {self.label_fn!r}; choose one of "
                              f"{', '.join(LABEL_FUNCTIONS)}")
        pos = ("dufo_resolution_m", "dufo_max_range_m", "cluster_epsilon_m", "cluster_alpha",
               "dufocluster_epsilon_m", "nnd_max_m", "blind_probe_m", "blind_max_range_m")
        nonneg = ("dufo_d_s_m", "dufo_min_range_m", "dufo_cluster_max_dist_m", "nnd_tau_m",
                  "tau1", "tau2", "fallback_sensor_height_m", "temporal_radius_m",
                  "temporal_min_vote", "temporal_min_ratio", "noise_inherit_m",
                  "blind_nnd_ratio", "blind_nnd_tau_m", "blind_max_seen",
                  "blind_spacing_factor", "blind_persist_m", "blind_persist_fraction")
        for name in pos + nonneg:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v < 0 or (name in pos and v == 0):
                raise ConfigError(f"{name}: {v!r} must be a finite number "
                                  f"{'> 0' if name in pos else '>= 0'}")
        ints = {"dufo_d_p": 0, "dufo_cluster_depth": 0, "dufo_cluster_min_points": 1,
                "dufo_num_threads": 0, "dufo_origin_slices": 0, "window_frames": 1, "cluster_min_size": 2,
                "dufocluster_min_size": 2, "dufocluster_min_points": 2, "hdbscan_jobs": 1,
                "temporal_min_matched": 1, "blind_spacing_k": 1}
        for name, lo in ints.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ConfigError(f"{name}: {v!r} must be an integer >= {lo}")
        if self.dufo_min_range_m >= self.dufo_max_range_m:
            raise ConfigError(f"dufo_min_range_m: {self.dufo_min_range_m} must be below "
                              f"dufo_max_range_m {self.dufo_max_range_m}")
        if self.nnd_tau_m >= self.nnd_max_m:
            raise ConfigError(f"nnd_tau_m: {self.nnd_tau_m} must be below nnd_max_m {self.nnd_max_m}")
        if self.blind_nnd_tau_m >= self.nnd_max_m:
            raise ConfigError(f"blind_nnd_tau_m: {self.blind_nnd_tau_m} must be below nnd_max_m "
                              f"{self.nnd_max_m}")
        for name in ("temporal_min_vote", "temporal_min_ratio", "blind_nnd_ratio", "blind_max_seen",
                     "blind_persist_fraction"):
            if getattr(self, name) > 1:
                raise ConfigError(f"{name}: {getattr(self, name)} is a fraction, in [0, 1]")
        if self.tau1 > 1 or self.tau2 > 1:
            raise ConfigError(f"tau1/tau2: {self.tau1}/{self.tau2} are fractions of a cluster, in [0, 1]")

    def reference_equivalent(self) -> "AutoLabelConfig":
        """This config with every deviation from the reference at its reference value
        (:data:`REFERENCE_VALUES`): the labels the OpenSceneFlow auto-labeller would give."""
        return replace(self, **REFERENCE_VALUES)

    def deviations(self) -> dict:
        """The fields that differ from the reference's values, name → value."""
        return {k: getattr(self, k) for k, v in REFERENCE_VALUES.items() if getattr(self, k) != v}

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

    def blind_nnd_threshold(self, sensor_period_s: float) -> float:
        """The blind rule's NND distance in metres (scaled like τ_d, see ``nnd_scale_tau``)."""
        scale = float(sensor_period_s) / REFERENCE_PERIOD_S
        return self.blind_nnd_tau_m * (scale if self.nnd_scale_tau else 1.0)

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


#: The reference's value of every field whose default deviates from it (or that switches a
#: deviation on): :meth:`AutoLabelConfig.reference_equivalent` sets these.
REFERENCE_VALUES: dict = {"dufo_origin_slices": 0, "blind_nnd_ratio": 0.0, "temporal_radius_m": 0.0,
                          "noise_inherit_m": 0.0}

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
