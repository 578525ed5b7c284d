"""Evaluation of the detector (and, from its own module, the localization)."""
