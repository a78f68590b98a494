"""Warp kernels: batched catheter insertions, forces per component, gradients through wp.Tape."""

from vascsim.kernels.simulator import Forces, Simulator, motion_batch

__all__ = ["Forces", "Simulator", "motion_batch"]
