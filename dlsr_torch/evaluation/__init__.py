"""Evaluation: recognition accuracy, nested cross-validation (and, later, detection)."""
