"""The spatial-arm branches of ``softarm fit`` and ``softarm validate`` (manifest ``[arm] model = "spatial"``).

``softarm fit`` routes here when the records' manifest describes a spatial arm
(:func:`sensing.pipeline.spatial_load.is_spatial_manifest`), ``softarm validate`` when PARAMS is a
spatial params.toml (``[arm] model = "spatial"``).  The records go through
:func:`~sensing.pipeline.spatial_load.load_spatial_experiments` (mocap -> ``(dx, dy, dL)``, RTS
smoother, gravity into the base frame), the fit through
:func:`~sensing.pipeline.spatial_fit.fit_spatial` (a held-out part as for planar arms) and the
outputs through :mod:`sensing.pipeline.spatial_outputs`.  A JSON summary goes to stdout; every fit %
in it names its basis (``held_out_*`` / ``in_sample_*``, or ``fit_basis`` for a validation).
"""

from __future__ import annotations

import json
import tomllib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import typer

__all__ = ["is_spatial_params", "refuse_planar_options", "run_spatial_fit", "run_spatial_validate"]


def is_spatial_params(path: Path) -> bool:
    """Whether ``path`` is a spatial params.toml (``[arm] model = "spatial"``); False for anything unreadable
    (the planar reader then says what is wrong)."""
    try:
        doc = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return False
    arm = doc.get("arm")
    return isinstance(arm, Mapping) and arm.get("model") == "spatial"


def refuse_planar_options(given: Mapping[str, Any]) -> None:
    """Refuse the options that only a planar fit takes (``option -> value``; None or False: not given)."""
    from sysid.errors import ParameterError

    bad = [k for k, v in given.items() if v not in (None, False, [], ())]
    if bad:
        raise ParameterError(f"{', '.join(bad)}: not taken by the fit of a spatial arm ([arm] model = \"spatial\"); "
                             "drop them (the spatial fit takes --mass-kg or --arm, --gamma-grid, --gamma-mode, "
                             "--dead-time-grid, --max-nfev, --bootstrap, --seed, --holdout)")


def _settings(options: Mapping[str, Any]) -> Any:
    from sensing.pipeline.settings import grid_from_spec
    from sysid.identify.spatial_fit import SpatialFitSettings

    kw: dict[str, Any] = {}
    if options.get("gamma_grid") is not None:
        kw["gamma_grid"] = grid_from_spec(options["gamma_grid"], "--gamma-grid")
    if options.get("dead_time_grid") is not None:
        kw["dead_time_grid"] = grid_from_spec(options["dead_time_grid"], "--dead-time-grid")
    for key, name in (("gamma_mode", "gamma_mode"), ("max_nfev", "max_nfev"), ("bootstrap", "n_bootstrap"),
                      ("seed", "seed")):
        if options.get(key) is not None:
            kw[name] = options[key]
    return SpatialFitSettings(**kw)


def run_spatial_fit(recordings: Sequence[Path], out: Path, manifest: Any, *, mass_kg: list[float] | None,
                    arm: Path | None, holdout: Any, figures: bool, force: bool, load_options: Mapping[str, Any],
                    fit_options: Mapping[str, Any], say: Callable[[str], None]) -> None:
    """``softarm fit`` for a spatial arm: load, fit with a held-out part, write DIR, print the JSON summary.

    Parameters
    ----------
    recordings, out, manifest
        As ``softarm fit`` (the output path already checked).
    mass_kg, arm
        Masses [kg] (one or one per segment) or a spatial params.toml with them.
    holdout
        ``"auto"``, ``"none"`` or a fraction.
    figures, force
        Draw the figures; replace an existing DIR.
    load_options
        ``smoother``, ``max_bridge_s``, ``min_duration_s``, ``measurement_var``, ``straight``, ``q_checks``.
    fit_options
        ``gamma_grid``, ``dead_time_grid``, ``gamma_mode``, ``max_nfev``, ``bootstrap``, ``seed`` (None: default).
    say
        Progress lines.
    """
    from sensing.pipeline.spatial_fit import fit_spatial
    from sensing.pipeline.spatial_load import load_spatial_experiments, spatial_prior
    from sensing.pipeline.spatial_outputs import write_spatial_fit_outputs

    settings = _settings(fit_options)  # bad options fail before the data are read
    data = load_spatial_experiments(recordings, manifest, progress=say, **load_options)
    man = manifest if manifest is not None else Path(recordings[0]).parent / "manifest.toml"
    man = man[0] if isinstance(man, list) else man
    prior = spatial_prior(data, man, masses_kg=(mass_kg[0] if mass_kg and len(mass_kg) == 1 else mass_kg),
                          params=arm)
    fit = fit_spatial(data, prior, holdout=holdout, settings=settings, progress=say)
    paths = write_spatial_fit_outputs(out, fit, data, force=force, figures=figures, extra_settings={
        "command": "softarm fit", "model": "spatial", "masses_from": str(arm) if arm is not None else "--mass-kg",
        "estimation_options": {k: v for k, v in load_options.items() if v is not None}})
    say(f"wrote {paths.params} and {paths.report}/")
    p, res = fit.params, fit.result
    held = fit.held_out
    typer.echo(json.dumps({
        "params": str(paths.params), "report": str(paths.report), "model": "spatial",
        "coordinates": [f"{k}{i + 1}" for i in range(p.n_segments) for k in ("dx", "dy", "dL")],
        "bending_stiffness_Nm_per_rad": p.bending_stiffness.tolist(),
        "elongation_stiffness_N_per_m": p.elongation_stiffness.tolist(),
        "bending_damping_Nms_per_rad": p.bending_damping.tolist(),
        "elongation_damping_Ns_per_m": p.elongation_damping.tolist(),
        "gain_per_unit": p.actuation.gain.tolist(), "gamma_s": p.actuation.gamma.tolist(),
        "gravity_base_m_per_s2": list(p.gravity) if p.gravity is not None else None,
        "fitted": {nm: [float(v), float(lo), float(hi)] for nm, v, (lo, hi) in zip(res.free, res.estimate,
                                                                                  res.interval95)},
        "in_sample_fit_percent": fit.in_sample.fit_percent.tolist(),
        "held_out_fit_percent": None if held is None else held.fit_percent.tolist(),
        "held_out_fit_percent_vs_measured_q": None if held is None else held.fit_percent_vs_measured_q.tolist(),
        "held_out_noise_ceiling_fit_percent": None if held is None or held.noise_ceiling_fit_percent is None
        else held.noise_ceiling_fit_percent.tolist(),
        "held_out": fit.plan.note, "model_mismatch": fit.model_mismatch,
        "model_mismatch_reasons": list(fit.mismatch_reasons), "intervals_reliable": not fit.model_mismatch,
        "occlusions": data.occlusion_lines(), "seconds": fit.seconds,
    }, indent=2))


def run_spatial_validate(params: Path, recordings: Sequence[Path], manifest: Any, folder: Path, *, figures: bool,
                         force: bool, load_options: Mapping[str, Any], say: Callable[[str], None]) -> None:
    """``softarm validate`` for a spatial params.toml: simulate it on the records and score it (held-out fit %).

    The basis (held-out, in-sample or partly in-sample) comes from the params file's provenance
    and held-out plan (:func:`sensing.pipeline.holdout.validation_basis`).
    """
    from sensing.pipeline.holdout import validation_basis
    from sensing.pipeline.spatial_fit import validate_spatial
    from sensing.pipeline.spatial_load import load_spatial_experiments
    from sensing.pipeline.spatial_outputs import write_spatial_validation_outputs
    from sysid.fileio import sha256_file
    from sysid.model.spatial_params import SpatialArmParams

    arm = SpatialArmParams.load(params)
    extra = tomllib.loads(Path(params).read_text(encoding="utf-8"))
    data = load_spatial_experiments(recordings, manifest, progress=say, **load_options)
    basis = validation_basis(extra, [sha256_file(p) for p in data.inputs])
    say(f"validate: simulating {arm.name or 'the arm'} on {len(data)} record(s)")
    score, traces = validate_spatial(arm, data, basis)
    say(f"validate: {basis} fit {[round(float(v), 2) for v in score.fit_percent]} % per coordinate"
        + ("" if basis == "held-out" else " (the fit saw these records: not a validation)"))
    paths = write_spatial_validation_outputs(folder, score, traces, data, params_path=params, basis=basis,
                                             force=force, figures=figures,
                                             extra={"command": "softarm validate", "model": "spatial"})
    say(f"wrote {paths.folder}/")
    typer.echo(json.dumps({
        "folder": str(paths.folder), "model": "spatial", "fit_basis": basis,
        "coordinates": [f"{k}{i + 1}" for i in range(arm.n_segments) for k in ("dx", "dy", "dL")],
        "fit_percent": score.fit_percent.tolist(), "fit_percent_vs_measured_q": score.fit_percent_vs_measured_q.tolist(),
        "noise_ceiling_fit_percent": None if score.noise_ceiling_fit_percent is None
        else score.noise_ceiling_fit_percent.tolist(),
        "rmse_m": score.rmse_m.tolist(), "occlusions": data.occlusion_lines(),
    }, indent=2))
