"""Lean real-time runtime (numpy and the core only): serves a model to the console."""
