"""ISO 9283 metrics and their tables."""
