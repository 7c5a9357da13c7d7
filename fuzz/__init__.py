"""Fuzzing of the C update-segment loader (see fuzz/run.py)."""
