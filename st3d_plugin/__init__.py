"""LiDAR Distillation (Wei et al., ECCV 2022) as a plugin for ST3D-style UDA of LiDAR detectors.

The layers and the rule between them: docs/architecture.md ("Floors"), checked by
tests/test_layers.py. Importing the package is cheap: nothing here imports torch.
"""
__version__ = "0.1.0"
