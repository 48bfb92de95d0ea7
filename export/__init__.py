"""Export (placeholder)."""
