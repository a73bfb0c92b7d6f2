"""The SeFlow++ auto-labeller (HiMo paper Sec. IV-A; reference-method.md §3): per-point dynamic
labels for self-supervised scene-flow training, computed from the LiDAR sequence alone.

Pipeline per scene: DUFOMap over a sliding window (``dufo``, :mod:`.dufo`) → HDBSCAN clusters
(``cluster``, ``dufocluster``, :mod:`.cluster`) → nearest-neighbour distance to the next sweep
(``nnd``, :mod:`.nnd`) → a label function (``label``, :mod:`.labels`: ``seflow_auto`` or
``seflowpp_auto``) → scene-level refinements that deviate from the reference (:mod:`.temporal`:
the temporal cluster vote, the blind rule for clusters DUFOMap cannot see into, HDBSCAN noise
inheritance; all options, ``AutoLabelConfig.reference_equivalent()`` turns them off). Settings:
:mod:`.config`; measured quality: ``docs/autolabel-results.md``.

    from himo_lib.autolabel import autolabel_scene, write_labeled_scene
    labels = autolabel_scene(scene, "av2", progress=True)
    write_labeled_scene(scene, labels, "labeled.h5")

The command line is ``himo autolabel SCENE -o LABELED.h5``.
"""

from .config import (AUTOLABEL_PRESETS, DEFAULT_WINDOW_FRAMES, LABEL_FUNCTIONS, REFERENCE_VALUES,
                     AutoLabelConfig, get_autolabel_preset)
from .core import (LABEL_DATASETS, AutoLabels, FrameLabels, apply_label_fn, autolabel_scene,
                   write_labeled_scene)
from .labels import seflow_auto, seflowpp_auto, shift_cluster_id

__all__ = ["AutoLabelConfig", "AUTOLABEL_PRESETS", "get_autolabel_preset", "FrameLabels",
           "AutoLabels", "autolabel_scene", "write_labeled_scene", "LABEL_DATASETS",
           "LABEL_FUNCTIONS", "DEFAULT_WINDOW_FRAMES", "apply_label_fn", "seflow_auto",
           "seflowpp_auto", "shift_cluster_id", "REFERENCE_VALUES"]
