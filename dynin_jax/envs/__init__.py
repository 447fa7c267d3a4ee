"""Simulated environments (imports nothing else of the package; knows no model or policy)."""
