"""Losses and metrics: small pure torch functions with documented shapes and units."""
