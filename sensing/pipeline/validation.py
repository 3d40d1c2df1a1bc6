"""Validation of an identified arm on held-out experiments: :func:`validate_arm`, :func:`measured_fit_percent`."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from sensing.pipeline.load import ExperimentSet
from sysid.errors import DataError
from sysid.identify.experiment import Experiment
from sysid.model.params import ArmParams

if TYPE_CHECKING:  # pragma: no cover
    from sysid.identify.validation import ValidationReport

__all__ = [
    "measured_fit_percent",
    "validate_arm",
]

def validate_arm(
    params: ArmParams | str | Path,
    data: ExperimentSet | Sequence[Experiment],
    *,
    commands: Sequence[tuple[Any, Any] | None] | None = None,
    initial_state: Literal["rest", "measured"] = "rest",
    max_lag: int = 20,
) -> ValidationReport:
    """Simulate ``params`` on held-out experiments and compare with the smoothed measured ``q``.

    Parameters
    ----------
    params
        The identified arm or its ``params.toml``.
    data
        Held-out experiments (never the fit records).
    commands
        Command records for plain experiments (an :class:`~sensing.pipeline.load.ExperimentSet` brings its own).
    initial_state
        ``"rest"`` (each record starts at rest) or ``"measured"``.
    max_lag
        Largest lag of the residual whiteness test.

    Returns
    -------
    ValidationReport
        :func:`sysid.identify.validation.validate`'s report against ``Experiment.q`` (the RTS estimate); the
        fit against the raw measurement is in :func:`measured_fit_percent`.
    """
    from sysid.identify.results import read_params_toml
    from sysid.identify.validation import validate

    p = params if isinstance(params, ArmParams) else read_params_toml(params)[0]
    if isinstance(data, ExperimentSet):
        if p.n_segments != data.n_segments or p.n_actuators != data.n_actuators:
            raise DataError(f"params: {p.n_segments} segments / {p.n_actuators} actuators, but the recordings have "
                            f"{data.n_segments} / {data.n_actuators}; validate with the arm's own recordings")
        return validate(p, list(data.experiments), commands=list(data.commands), initial_state=initial_state,
                        max_lag=max_lag)
    return validate(p, list(data), commands=commands, initial_state=initial_state, max_lag=max_lag)


def measured_fit_percent(report: ValidationReport, data: ExperimentSet) -> np.ndarray:
    """Per-segment fit [%] of the report's predictions against the raw measured ``q`` (frames only).

    Its ceiling is ``100 (1 - sigma / std(q))`` with ``sigma`` the mocap noise on ``q``.
    """
    from sysid.identify.validation import fit_percent

    y = np.concatenate(list(data.measured_q))
    yh = np.concatenate(list(report.predictions))
    ok = np.all(np.isfinite(y), axis=1)
    return fit_percent(y[ok], yh[ok])
