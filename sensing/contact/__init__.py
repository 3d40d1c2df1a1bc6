"""Contact: the momentum observer, event detection and isolation, and contact scenarios.

``observer`` estimates the external generalised torque from q, q-dot and u; ``detect``
turns residuals into contact events with a segment and a force; ``scenario`` simulates
walls and force pulses with known truth.
"""

from __future__ import annotations

from sysid.lazy import lazy_attributes

_WHERE = {
    "Thresholds": "sensing.contact.detect",
    "ContactEvent": "sensing.contact.detect",
    "calibrate_thresholds": "sensing.contact.detect",
    "detect_events": "sensing.contact.detect",
    "estimate_force": "sensing.contact.detect",
    "estimate_forces": "sensing.contact.detect",
    "events_json": "sensing.contact.detect",
    "events_table": "sensing.contact.detect",
    "false_alarm_rate": "sensing.contact.detect",
    "EVENT_COLUMNS": "sensing.contact.detect",
    "RCOND": "sensing.contact.detect",
    "ContactReport": "sensing.contact.detect",
    "observe_recording": "sensing.contact.detect",
    "MomentumObserver": "sensing.contact.observer",
    "QuasiStaticObserver": "sensing.contact.observer",
    "ObserverResult": "sensing.contact.observer",
    "actuator_efforts": "sensing.contact.observer",
    "load_params": "sensing.contact.observer",
    "model_terms": "sensing.contact.observer",
    "ContactScenario": "sensing.contact.scenario",
    "TrueContact": "sensing.contact.scenario",
    "ScenarioRun": "sensing.contact.scenario",
    "wall_and_pulses": "sensing.contact.scenario",
    "simulate_scenario": "sensing.contact.scenario",
    "true_contacts": "sensing.contact.scenario",
    "scenario_recording": "sensing.contact.scenario",
    "scenario_manifest": "sensing.contact.scenario",
    "write_scenario": "sensing.contact.scenario",
    "TRUTH_PREFIX": "sensing.contact.scenario",
}
"""Public name -> the module that defines it (imported on first use)."""

__all__ = sorted(_WHERE)

__getattr__, __dir__ = lazy_attributes(__name__, _WHERE)
