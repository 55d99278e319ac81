"""Evaluation (above :mod:`sfmap_tools.importers`, which read ground truth): localization
metrics (:mod:`.metrics`) and the plots of maps and metrics (:mod:`.plots`).

The names of :mod:`.metrics` are importable from here (``sfmap_tools.evaluate`` was one module
before the layers).
"""

from .metrics import (
    MATCH_MODES,
    GroundTruth,
    evaluate_results,
    plot_evaluation,
    read_ground_truth,
    read_results,
    results_scale,
)

__all__ = ["MATCH_MODES", "GroundTruth", "evaluate_results", "plot_evaluation",
           "read_ground_truth", "read_results", "results_scale"]
