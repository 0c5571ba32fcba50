"""Evaluation: trained checkpoints as environment policies, and success-rate reports."""
