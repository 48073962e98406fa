"""Data formats and preparation: the one view-grid format and the converters into it."""
