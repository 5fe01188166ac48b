"""Evaluation: metrics (numpy + OpenCV), benchmark pipelines, baselines and reports."""
