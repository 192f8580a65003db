"""Wheel feedback: CAN frames → checked wheel samples → odometry steps (pure: no I/O, no clocks).

- :mod:`.plan` — the plan compiled once from the protocol and the drive model, one entry per receive id;
- :mod:`.estimator` — the wheel states, the one step rule, the per-frame handlers of the plan;
- :mod:`.pipeline` — :class:`FeedbackPipeline`, what the bridge and ``replay`` feed frames into;
- :mod:`.batch` — the batch executor of the same plan and rule for whole logs (numpy);
- :mod:`.rules` — the rule's thresholds and :class:`ImplausibleFeedback`.
"""

from amrbridge.feedback.estimator import Estimator, FrameHandler, OdometryStep, WheelState
from amrbridge.feedback.pipeline import FeedbackPipeline
from amrbridge.feedback.plan import Carries, FeedbackPlan, RxPlan, compile_plan
from amrbridge.feedback.rules import CARRY, JUMP_WINDOW, MIN_STEP, ImplausibleFeedback

__all__ = [
    "CARRY",
    "JUMP_WINDOW",
    "MIN_STEP",
    "Carries",
    "Estimator",
    "FeedbackPipeline",
    "FeedbackPlan",
    "FrameHandler",
    "ImplausibleFeedback",
    "OdometryStep",
    "RxPlan",
    "WheelState",
    "compile_plan",
]
