"""The localizer: coarse retrieval (single frame, SAS), matching, PnP and the factor graph."""

from .localizer import (
    STATUSES,
    LocalizationResult,
    Localizer,
    LocalizerConfig,
    LocalizerError,
    LocalizerWarning,
)

__all__ = ["STATUSES", "LocalizationResult", "Localizer", "LocalizerConfig", "LocalizerError",
           "LocalizerWarning"]
