"""Describing images (above :mod:`sfmap_tools.common`): local features (:mod:`.features`),
registered ONNX models (:mod:`.models`, exported by :mod:`.model_export`), the built-in VLAD
global descriptor (:mod:`.vlad`), descriptor sets of maps (:mod:`.descriptor_sets`) and
retrieval of map frames for query images (:mod:`.retrieve`).
"""
