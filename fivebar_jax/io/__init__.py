"""File formats: one module per format, each reading, writing and validating it."""
