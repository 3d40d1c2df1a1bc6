"""Orchestration: recordings to experiments, fit and validate, reports, the bundled datasets.

``workflow`` chains the stages as ``softarm fit`` and ``softarm validate`` do;
``report`` writes the HTML reports; ``datasets`` makes and checks the bundled datasets.
"""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "DatasetInfo": "sensing.pipeline.datasets",
    "GeneratedDataset": "sensing.pipeline.datasets",
    "DATASETS": "sensing.pipeline.datasets",
    "dataset_names": "sensing.pipeline.datasets",
    "generate_dataset": "sensing.pipeline.datasets",
    "bundled_root": "sensing.pipeline.datasets",
    "dataset_folder": "sensing.pipeline.datasets",
    "card_checksums": "sensing.pipeline.datasets",
    "verify_dataset": "sensing.pipeline.datasets",
    "arm_experiments": "sensing.pipeline.datasets",
    "read_dataset_recording": "sensing.pipeline.datasets",
    "quantise_recording": "sensing.pipeline.datasets",
    "compare_regenerated": "sensing.pipeline.datasets",
    "CARD_NAME": "sensing.pipeline.datasets",
    "MANIFEST_NAME": "sensing.pipeline.datasets",
    "Report": "sensing.pipeline.report",
    "Section": "sensing.pipeline.report",
    "figure_png": "sensing.pipeline.report",
    "plot_residuals": "sensing.pipeline.report",
    "plot_tracking": "sensing.pipeline.report",
    "plot_surface": "sensing.pipeline.report",
    "plot_observer": "sensing.pipeline.report",
    "ArmFit": "sensing.pipeline.workflow",
    "ExperimentSet": "sensing.pipeline.workflow",
    "FitOutputs": "sensing.pipeline.workflow",
    "FitSettings": "sensing.pipeline.workflow",
    "ValidationOutputs": "sensing.pipeline.workflow",
    "arm_guess": "sensing.pipeline.workflow",
    "fit_arm": "sensing.pipeline.workflow",
    "grid_from_spec": "sensing.pipeline.workflow",
    "load_experiments": "sensing.pipeline.workflow",
    "measured_fit_percent": "sensing.pipeline.workflow",
    "piecewise_constant": "sensing.pipeline.workflow",
    "step_response_metrics": "sensing.pipeline.workflow",
    "validate_arm": "sensing.pipeline.workflow",
    "write_fit_outputs": "sensing.pipeline.workflow",
    "write_validation_outputs": "sensing.pipeline.workflow",
}
"""Public name -> the module that defines it (imported on first use)."""

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'sensing.pipeline' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_WHERE))
