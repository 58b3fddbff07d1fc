"""Evaluation and reproduction scripts (run through ``evaluate.py``)."""
