"""A synthetic talking-head corpus with known mouth parameters."""
