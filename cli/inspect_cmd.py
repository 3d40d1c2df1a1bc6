"""``softarm inspect LOG``: list what a recording holds and draft a manifest for it."""

from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import Annotated

import typer

from cli.app import app, check_output_path, err_console
from sysid.fileio import atomic_write_text

__all__ = ["inspect", "format_table"]


def _num(x: float, digits: int = 4) -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{digits}g}"


def format_table(rows: list[list[str]], header: list[str]) -> str:
    """Plain fixed-width text table (no colour, safe to pipe)."""
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths)).rstrip()]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    return "\n".join(lines)


@app.command("inspect")
def inspect(
    log: Annotated[Path, typer.Argument(help="Recording: .mcap, .db3, bag folder, .csv, .parquet, .c3d, HSA folder.")],
    manifest_out: Annotated[Path | None, typer.Option(
        "--manifest-out", help="Write a commented draft manifest (TOML) to this file.")] = None,
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing --manifest-out file.")] = False,
    time_column: Annotated[str | None, typer.Option(
        "--time-column", help="Tables: name of the time column.")] = None,
    time_unit: Annotated[str | None, typer.Option(
        "--time-unit", help="Tables: unit of the time column (ns, us, ms, s).")] = None,
) -> None:
    """List every channel of LOG (type, count, rate, duration, gaps) and optionally draft a manifest."""
    from sensing.io import describe_recording, detect_format, read_recording
    from sensing.io.manifest import draft_manifest

    if manifest_out is not None:
        # fail before the (possibly long) read; never over the recording itself
        check_output_path(manifest_out, [log], force=force, kind="file", option="--manifest-out")
    options = {k: v for k, v in (("time_column", time_column), ("time_unit", time_unit)) if v is not None}
    fmt = detect_format(log)
    err_console.print(f"reading {log} ({fmt})", markup=False, soft_wrap=True)
    rec = read_recording(log, **options)  # its warnings go to the command line's "warning: ..." lines
    infos = describe_recording(rec)
    if fmt in ("mcap", "rosbag2"):
        try:
            from sensing.io.mcap_io import mcap_summary

            topics = mcap_summary(log)
        except ImportError:
            topics = []
        if topics:
            rows = [[t.topic, t.message_type or "-", str(t.count), _num(t.rate_hz), _num(t.duration_s),
                     _num(t.largest_gap_s)] for t in topics]
            typer.echo(format_table(rows, ["topic", "type", "count", "rate_hz", "duration_s", "largest_gap_s"]))
            typer.echo("")
            by_topic = {t.topic: t.message_type for t in topics}
            infos = [
                type(i)(**{**i.__dict__, "type": i.type or next(
                    (by_topic[t] for t in sorted(by_topic, key=len, reverse=True)
                     if i.source == t or i.name.startswith(t)), "")})
                for i in infos
            ]
    from sensing.mocap.estimate import count_missing

    # the reader lists the gaps it saw; NaN samples and absent frames on a regular clock are counted
    # here too, per channel, so that a channel with dropped frames never reads "gaps 0, missing 0"
    counted = {i.name: count_missing(rec.channels[i.name].t_ns, rec.channels[i.name].values) for i in infos}
    rows = [
        [i.name, i.kind, i.type or "-", i.unit or "-", str(len(i.fields)), str(i.count), _num(i.rate_hz),
         _num(i.duration_s), str(max(i.n_gaps, counted[i.name][0])), str(max(i.n_missing, counted[i.name][1])),
         _num(i.largest_gap_s)]
        for i in infos
    ]
    typer.echo(format_table(rows, ["channel", "kind", "type", "unit", "fields", "count", "rate_hz", "duration_s",
                                   "gaps", "missing", "largest_gap_s"]))
    for w in rec.metadata.get("warnings", []) or []:
        # not every reader emits what it records; the command line shows each distinct text once
        warnings.warn(str(w), UserWarning, stacklevel=1)
    if manifest_out is not None:
        atomic_write_text(manifest_out, draft_manifest(rec), force=force)
        err_console.print(f"wrote draft manifest {manifest_out}; edit the roles before using it", markup=False, soft_wrap=True)
    else:
        err_console.print("draft a manifest with --manifest-out draft.toml", markup=False, soft_wrap=True)
