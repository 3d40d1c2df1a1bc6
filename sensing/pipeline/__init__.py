"""Orchestration: recordings to experiments, fit and validate, reports, the bundled datasets.

The library side of ``softarm fit`` and ``softarm validate`` (and of the fit stage of
``softarm demo``)::

    recordings + manifest ──load_experiments──► ExperimentSet ──fit_arm──► ArmFit ──write_fit_outputs──► out/
      (read_recording, apply_manifest,           (experiments,      (ArmIdentifier)     params.toml
       mocap → q, RTS smoother,                   commands on their                     report/{metrics.json,
       known loads → f_ext)                       own clock, raw q)                            summary.md,
                                                                                               report.html, *.png}
    params.toml + held-out recordings ──load_experiments──► validate_arm ──write_validation_outputs──► out/

``settings`` holds :class:`FitSettings`; ``load`` turns recordings into an :class:`ExperimentSet`;
``fit`` identifies the arm (:func:`fit_arm`), keeping out the part ``holdout`` chooses and scoring
the model there; ``validation`` compares it with held-out records;
``outputs`` writes the fit's and the validation's folders; ``report`` writes the HTML reports;
``datasets`` makes and checks the bundled datasets; ``rod_records`` records a simulated elastic
rod as a lab would (the mismatch benchmark's plant).  ``spatial_load``, ``spatial_fit`` and
``spatial_outputs`` do the loading, fit, scores and outputs for spatial arms (manifest ``[arm] model =
"spatial"``, ``q = (dx, dy, dL)`` per segment); ``spatial_datasets`` makes the ``sopra_sim`` dataset.
"""

from __future__ import annotations

from sysid.lazy import lazy_attributes

_WHERE = {
    "DatasetInfo": "sensing.pipeline.datasets",
    "RodRecord": "sensing.pipeline.rod_records",
    "write_rod_session": "sensing.pipeline.rod_records",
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
    "FitSettings": "sensing.pipeline.settings",
    "Progress": "sensing.pipeline.settings",
    "grid_from_spec": "sensing.pipeline.settings",
    "say": "sensing.pipeline.settings",
    "ExperimentSet": "sensing.pipeline.load",
    "arm_guess": "sensing.pipeline.load",
    "load_experiments": "sensing.pipeline.load",
    "piecewise_constant": "sensing.pipeline.load",
    "HeldOutScore": "sensing.pipeline.holdout",
    "plan_holdout": "sensing.pipeline.holdout",
    "ArmFit": "sensing.pipeline.fit",
    "fit_arm": "sensing.pipeline.fit",
    "measured_fit_percent": "sensing.pipeline.validation",
    "validate_arm": "sensing.pipeline.validation",
    "FitOutputs": "sensing.pipeline.outputs",
    "ValidationOutputs": "sensing.pipeline.outputs",
    "prediction_recordings": "sensing.pipeline.outputs",
    "step_response_metrics": "sensing.pipeline.outputs",
    "write_fit_outputs": "sensing.pipeline.outputs",
    "write_validation_outputs": "sensing.pipeline.outputs",
}
"""Public name -> the module that defines it (imported on first use)."""

__all__ = sorted(_WHERE)

__getattr__, __dir__ = lazy_attributes(__name__, _WHERE)
