"""Wheel feedback: CAN frames → checked wheel samples → odometry steps (pure: no I/O, no clocks)."""

from amrbridge.feedback.pipeline import FeedbackPipeline

__all__ = ["FeedbackPipeline"]
