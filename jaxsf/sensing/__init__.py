"""Sensing: the line laser and the surface estimator."""
