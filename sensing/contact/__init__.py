"""Contact: the momentum observer, event detection and isolation, and contact scenarios.

``observer`` estimates the external generalised torque from q, q-dot and u; ``noise`` models its
free-motion noise and sets thresholds; ``isolation`` finds the contact point and force;
``online`` detects events sample by sample; ``records`` holds events and reports; ``detect`` runs
the whole path on a recording (and keeps the per-segment threshold rule); ``refine`` re-estimates an
event's plateau and peak force once it has ended; ``dobkf`` is the disturbance-observer Kalman
filter (state and external torque from one model-based filter); ``scenario`` simulates walls and
force pulses with known truth.
"""

from __future__ import annotations

from sysid.lazy import lazy_attributes

_WHERE = {
    "Thresholds": "sensing.contact.noise",
    "ResidualNoise": "sensing.contact.noise",
    "calibrate_thresholds": "sensing.contact.noise",
    "chi2_levels": "sensing.contact.noise",
    "false_alarm_rate": "sensing.contact.noise",
    "ContactEvent": "sensing.contact.records",
    "ContactReport": "sensing.contact.records",
    "events_json": "sensing.contact.records",
    "events_table": "sensing.contact.records",
    "EVENT_COLUMNS": "sensing.contact.records",
    "Isolation": "sensing.contact.isolation",
    "ForceTrack": "sensing.contact.isolation",
    "contact_candidates": "sensing.contact.isolation",
    "isolate": "sensing.contact.isolation",
    "force_track": "sensing.contact.isolation",
    "ContactDetector": "sensing.contact.online",
    "DetectorTrace": "sensing.contact.online",
    "detect_contacts": "sensing.contact.online",
    "detect_events": "sensing.contact.detect",
    "estimate_force": "sensing.contact.detect",
    "estimate_forces": "sensing.contact.detect",
    "RCOND": "sensing.contact.detect",
    "observe_recording": "sensing.contact.detect",
    "MomentumObserver": "sensing.contact.observer",
    "QuasiStaticObserver": "sensing.contact.observer",
    "ObserverResult": "sensing.contact.observer",
    "actuator_efforts": "sensing.contact.observer",
    "load_params": "sensing.contact.observer",
    "model_terms": "sensing.contact.observer",
    "refine_forces": "sensing.contact.refine",
    "DobResult": "sensing.contact.dobkf",
    "dob_filter": "sensing.contact.dobkf",
    "dob_smooth": "sensing.contact.dobkf",
    "measurement_covariance": "sensing.contact.dobkf",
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
