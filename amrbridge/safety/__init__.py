"""Safety rules (pure): admission, command limits, traction, wheel saturation, steering, slip checks."""

from amrbridge.safety.admission import Admission, Refusal, Refused
from amrbridge.safety.config import Action, Infeasible, Limits, Safety
from amrbridge.safety.gate import CommandGate, GateOutput
from amrbridge.safety.limits import AxisLimits
from amrbridge.safety.slip import SlipFlag, StopLatch, TrackingCheck, redundancy, residual_check

__all__ = ["Action", "Admission", "AxisLimits", "CommandGate", "GateOutput", "Infeasible", "Limits", "Refusal",
           "Refused", "Safety", "SlipFlag", "StopLatch", "TrackingCheck", "redundancy", "residual_check"]
