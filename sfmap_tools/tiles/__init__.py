"""ENU tile sets (above :mod:`sfmap_tools.curate`): cutting a map into tiles (:mod:`.write`)
and merging or sparsifying a tile set in place (:mod:`.update`).
"""
