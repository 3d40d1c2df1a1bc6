"""``softarm frf RECORDINGS... --out DIR``: FRFs from each actuator to each q, modes with intervals.

The recordings (any format ``softarm inspect`` reads) go through the manifest (``--manifest``, or
``manifest.toml`` beside each) and the same loading as ``softarm fit`` (mocap -> q); ``q`` is taken
as measured at every mocap frame.  Excite with a chirp, random signals or a periodic multisine
(``sysid.identify.frf.multisine``; then ``--window boxcar --block-s PERIOD --skip-s LEAD_IN``).
Several actuators may be excited at once with independent signals (or a zippered multisine).
``--params params.toml`` (e.g. ``softarm fit``'s) overlays that model's linearised FRF and lists
its modes beside the estimated ones.  ``DIR`` gets ``frf.json``, ``frf.csv``, ``modes.toml`` and
``report/`` (``report.html``, ``bode_u<j>.svg`` and ``.png``); it is built in a temporary sibling and
moved into place, an existing ``DIR`` replaced only with ``--force`` and never when it is, holds or
lies inside an input.  A JSON summary goes to stdout.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from cli.app import app, beside_manifests, check_output_path, err_console

__all__ = ["frf"]


def _bands(text: str | None) -> list[tuple[float, float]] | None:
    """``"lo:hi,lo:hi"`` [Hz] -> bands."""
    from sysid.errors import ParameterError

    if text is None:
        return None
    try:
        out = []
        for part in text.split(","):
            lo, hi = (float(x) for x in part.split(":"))
            out.append((lo, hi))
    except ValueError:
        raise ParameterError(f'--bands {text!r}: expected "lo:hi" in Hz, comma-separated, e.g. "1.5:2.2"') from None
    return out


@app.command("frf")
def frf(
    recordings: Annotated[list[Path], typer.Argument(help="Recordings with commands and frames (chirp, multisine, ...).")],
    out: Annotated[Path, typer.Option("--out", help="Output folder to create (frf.json, frf.csv, modes.toml, report/).")],
    manifest: Annotated[list[Path] | None, typer.Option(
        "--manifest", help="Manifest TOML: once for all recordings or once per recording "
                           "(default: manifest.toml beside each).")] = None,
    params: Annotated[Path | None, typer.Option(
        "--params", help="params.toml of a time-domain model (softarm fit) whose linearised FRF is overlaid.")] = None,
    block_s: Annotated[float | None, typer.Option(
        "--block-s", help="Welch block length \\[s] (frequency resolution 1/block); for a periodic multisine its "
                          "period (default: 1/8 of the shortest record, hann; the whole record, boxcar).")] = None,
    window: Annotated[str, typer.Option(
        "--window", help="hann (random or swept excitation, default) or boxcar (periodic excitation, whole periods).")] = "hann",
    overlap: Annotated[float | None, typer.Option(
        "--overlap", help="Block overlap fraction (default 0.5 for hann, 0 for boxcar).")] = None,
    skip_s: Annotated[float, typer.Option(
        "--skip-s", help="Leave out the first seconds of each record (the transient) \\[s].")] = 0.0,
    f_min: Annotated[float, typer.Option("--f-min", help="Lowest frequency kept \\[Hz].")] = 0.0,
    f_max: Annotated[float | None, typer.Option("--f-max", help="Highest frequency kept \\[Hz].")] = None,
    modes: Annotated[int, typer.Option("--modes", help="Number of resonances to fit (most prominent peaks).")] = 1,
    bands: Annotated[str | None, typer.Option(
        "--bands", help='Bands to fit one mode each, "lo:hi,lo:hi" \\[Hz] (instead of finding the peaks).')] = None,
    max_bridge_s: Annotated[float | None, typer.Option(
        "--max-bridge-s", help="Longest mocap occlusion bridged \\[s] (default 0.2); longer ones split the record.")] = None,
    figures: Annotated[bool, typer.Option("--figures/--no-figures", help="Draw the Bode plots.")] = True,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing output folder.")] = False,
) -> None:
    """Estimate FRFs with coherence from every command to every q; fit natural frequencies and damping."""
    from sensing.pipeline.frf import analyse_frf, load_frf_data, write_frf_outputs
    from sysid.errors import ParameterError
    from sysid.model.params import ArmParams

    check_output_path(out, [*recordings, *(manifest or []), params, *beside_manifests(recordings)], force=force)
    if window not in ("hann", "boxcar"):
        raise ParameterError(f"--window {window!r}: expected hann or boxcar")
    band_list = _bands(bands)
    model = ArmParams.load(params) if params is not None else None
    man = None if not manifest else (manifest[0] if len(manifest) == 1 else list(manifest))
    opts = {} if max_bridge_s is None else {"max_bridge_s": max_bridge_s}

    def say(msg: str) -> None:
        err_console.print(msg, markup=False)

    data = load_frf_data(recordings, man, progress=say, **opts)
    res = analyse_frf(data, block_s=block_s, window=window, overlap=overlap, skip_s=skip_s, f_min_hz=f_min,
                      f_max_hz=f_max, n_modes=modes, bands_hz=band_list, params=model, progress=say)
    for note in res.modal.notes:
        err_console.print(f"warning: {note}", markup=False)
    paths = write_frf_outputs(out, res, data, force=force, figures=figures,
                              extra={"command": "softarm frf", "params": str(params) if params else ""})
    say(f"wrote {paths['modes']} and {paths['report']}/")
    typer.echo(json.dumps({
        "frf_json": str(paths["frf_json"]), "frf_csv": str(paths["frf_csv"]), "modes_toml": str(paths["modes"]),
        "report": str(paths["report"]), "n_blocks": res.estimate.n_blocks, "block_s": res.estimate.block_s,
        "window": res.estimate.window,
        "modes": [md.to_dict() for md in res.modal.modes],
        "model_modes": res.model_modes, "notes": list(res.modal.notes),
        "fit": "in-sample (the modes are fitted to the FRFs of these records)",
    }, indent=2))
