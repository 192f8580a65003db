"""Safety rules (pure): command limits, traction, wheel saturation, steering, slip checks."""

from amrbridge.safety.config import Action, Infeasible, Limits, Safety
from amrbridge.safety.gate import CommandGate, GateOutput
from amrbridge.safety.limits import AxisLimits
from amrbridge.safety.slip import SlipFlag, TrackingCheck, redundancy, residual_check

__all__ = ["Action", "AxisLimits", "CommandGate", "GateOutput", "Infeasible", "Limits", "Safety", "SlipFlag",
           "TrackingCheck", "redundancy", "residual_check"]
