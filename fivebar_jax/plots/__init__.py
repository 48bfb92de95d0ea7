"""Figures (matplotlib, Agg backend, imported on first use)."""
