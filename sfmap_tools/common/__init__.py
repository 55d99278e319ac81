"""The bottom layer: what every tool shares and that depends on no other part of sfmap_tools.

Image reading (:mod:`.imageio`, :mod:`.orientation`), times (:mod:`.timeconv`), text tables of
sources (:mod:`.textio`), the parallel runner (:mod:`.parallel`), provenance entries, result
tables and GeoJSON, pose re-basing (:mod:`.poses`), copying frames between maps
(:mod:`.framecopy`) and re-encoding their images (:mod:`.recode`).
"""
