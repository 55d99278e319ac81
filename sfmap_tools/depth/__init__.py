"""Depth (above :mod:`sfmap_tools.common`; it imports no importer): the coarse depth grids
(:mod:`.grids`), the plane sweep (:mod:`.planesweep`), dense depth from posed frames
(:mod:`.densify`) and the sparse tracker that bounds its range (:mod:`.tracks`).
"""
