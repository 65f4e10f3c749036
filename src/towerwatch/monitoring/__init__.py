"""One surveillance cycle, pluggable detectors and the pure alarm rules."""

from towerwatch.monitoring.detector import Candidate, Detector, FlaggedPoints, FlagQueueFull
from towerwatch.monitoring.rules import (
    CycleResult,
    Decision,
    DeviceDecision,
    DeviceFault,
    Footprint,
    MeasuredObject,
    Refusal,
    RuleParams,
    assign_fingerprint,
    conservative_severity,
    decide_object,
    device_decisions,
    evaluate_cycle,
    resolved_device_codes,
)

__all__ = [
    "Candidate",
    "CycleResult",
    "Decision",
    "Detector",
    "DeviceDecision",
    "DeviceFault",
    "Footprint",
    "FlagQueueFull",
    "FlaggedPoints",
    "MeasuredObject",
    "Refusal",
    "RuleParams",
    "assign_fingerprint",
    "conservative_severity",
    "decide_object",
    "device_decisions",
    "evaluate_cycle",
    "resolved_device_codes",
]
