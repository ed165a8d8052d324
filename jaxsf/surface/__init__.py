"""The surface: B-spline ground truth and the estimated surface models."""
