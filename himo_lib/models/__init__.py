"""SeFlow++ (DeFlow++ network, self-supervised training, ONNX export, inference).

Layout (reference-method.md §4-§5):

- ``config``      typed network configuration with named presets (``full`` = the reference's,
                  ``compact`` = small enough to train and run on a 2-core CPU);
- ``deflowpp``    the 3-frame network in plain tensor ops (CPU + ONNX exportable);
- ``checkpoint``  the reference's Lightning checkpoint → this network;
- ``export``      ONNX export with a built-in parity check;
- ``infer``       loading a model file (.pt or .onnx) for inference (torch or ONNX Runtime);
- ``loss``, ``data``, ``train``  the SeFlow++ loss, 3-frame windows of auto-labelled scenes, training;
- ``weights/``    the shipped compact model.

torch is imported by these modules only; nothing else in himo_lib needs it.
"""
