"""Sweeps of calibrations and simulations on Ray (docs/scaling.md)."""
