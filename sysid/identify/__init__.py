"""Identification: actuators, the arm's stiffness, damping and gains, intervals and validation.

``actuator`` fits alpha/(gamma s+1)^2 with dead time per actuator; ``arm`` the grid search,
least squares and output-error refinement of the arm (:class:`ArmIdentifier`), on
``regression`` (the filtered equation error and its grid) and ``output_error`` (the simulations);
``identifiability`` the rank and Cramér-Rao checks; ``mismatch`` the sandwich (HAC) intervals
and the model-mismatch diagnosis; ``validation`` the output-error validation; ``experiment`` the :class:`Experiment` type; ``results`` params.toml;
``plots`` the figures.
"""

from __future__ import annotations

from sysid.lazy import lazy_attributes

_WHERE = {
    "ActuatorFit": "sysid.identify.actuator",
    "StepMetrics": "sysid.identify.actuator",
    "double_pole_step": "sysid.identify.actuator",
    "filter_bank": "sysid.identify.actuator",
    "filter_commands": "sysid.identify.actuator",
    "fit_actuator_records": "sysid.identify.actuator",
    "fit_actuators": "sysid.identify.actuator",
    "step_metrics": "sysid.identify.actuator",
    "step_metrics_table": "sysid.identify.actuator",
    "ArmIdentifier": "sysid.identify.arm",
    "Experiment": "sysid.identify.experiment",
    "bootstrap_intervals": "sysid.identify.identifiability",
    "check_excitation": "sysid.identify.identifiability",
    "family_intervals": "sysid.identify.identifiability",
    "interval_check": "sysid.identify.identifiability",
    "mismatch_diagnosis": "sysid.identify.mismatch",
    "sandwich_covariance": "sysid.identify.mismatch",
    "linear_analysis": "sysid.identify.identifiability",
    "output_error_analysis": "sysid.identify.identifiability",
    "ratio_intervals": "sysid.identify.identifiability",
    "regressor_diagnostics": "sysid.identify.identifiability",
    "SCALE_WEAK_FACTOR": "sysid.identify.identifiability",
    "SCALE_WEAK_MIN_HALF_WIDTH": "sysid.identify.identifiability",
    "rest_state": "sysid.identify.output_error",
    "simulate_experiments": "sysid.identify.output_error",
    "OE_MAX_STEPS": "sysid.identify.output_error",
    "OE_MAX_STEPS_PER_S": "sysid.identify.output_error",
    "SIM_ATOL": "sysid.identify.output_error",
    "SIM_RTOL": "sysid.identify.output_error",
    "figure_metadata": "sysid.identify.plots",
    "plot_actuator_fit": "sysid.identify.plots",
    "plot_cost_landscape": "sysid.identify.plots",
    "plot_intervals": "sysid.identify.plots",
    "plot_measured_vs_predicted": "sysid.identify.plots",
    "save_figure": "sysid.identify.plots",
    "EquationFilter": "sysid.identify.regression",
    "GridProblem": "sysid.identify.regression",
    "Regressor": "sysid.identify.regression",
    "SavitzkyGolay": "sysid.identify.regression",
    "ScaleReference": "sysid.identify.regression",
    "build_regressor": "sysid.identify.regression",
    "grid_costs": "sysid.identify.regression",
    "FitResult": "sysid.identify.results",
    "Interval": "sysid.identify.results",
    "LandscapeSummary": "sysid.identify.results",
    "read_params_toml": "sysid.identify.results",
    "write_params_toml": "sysid.identify.results",
    "toml_safe": "sysid.identify.results",
    "ValidationReport": "sysid.identify.validation",
    "autocorrelation": "sysid.identify.validation",
    "fit_percent": "sysid.identify.validation",
    "validate": "sysid.identify.validation",
    "vaf_percent": "sysid.identify.validation",
    "whiteness": "sysid.identify.validation",
}
"""Public name -> the module that defines it (imported on first use)."""

__all__ = sorted(_WHERE)

__getattr__, __dir__ = lazy_attributes(__name__, _WHERE)
