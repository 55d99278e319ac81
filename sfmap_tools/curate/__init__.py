"""Curating maps (above :mod:`sfmap_tools.common` and :mod:`sfmap_tools.georef`): co-visibility
(:mod:`.covis`), the policies that choose between frames (:mod:`.policies`), merge and sparsify
(:mod:`.merge`, with its selection steps public in :mod:`.selection`) and map statistics
(:mod:`.stats`).
"""
