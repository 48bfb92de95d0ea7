"""Identification (placeholder for the mapping test)."""
