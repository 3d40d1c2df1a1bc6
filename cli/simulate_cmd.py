"""``softarm simulate NAME --out DIR``: regenerate a bundled dataset, byte for byte."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from cli.app import app, check_output_path, err_console
from cli.inspect_cmd import format_table

__all__ = ["simulate_dataset"]


@app.command("simulate")
def simulate_dataset(
    name: Annotated[str | None, typer.Argument(help="Dataset to make (see --list).")] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Folder to create, e.g. datasets/NAME.")] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing folder.")] = False,
    list_: Annotated[bool, typer.Option("--list", help="List the datasets and exit.")] = False,
) -> None:
    """Make a bundled dataset (simulated recordings, manifest, truth and card) in a new folder."""
    from sensing.pipeline.datasets import DATASETS, generate_dataset
    from sysid.errors import ParameterError

    if list_ or name is None:
        rows = [[d.name, d.title] for d in DATASETS.values()]
        typer.echo(format_table(rows, ["dataset", "content"]))
        if name is None and not list_:
            err_console.print("make one with: softarm simulate NAME --out DIR", markup=False)
        return
    if out is None:
        raise ParameterError(f"--out: give the folder to create, e.g. --out datasets/{name}")
    if name not in DATASETS:
        raise ParameterError(f"unknown dataset {name!r}; the datasets are {', '.join(DATASETS)} (softarm simulate --list)")
    check_output_path(out, force=force)  # fail before simulating
    err_console.print(f"simulating {name}: {DATASETS[name].title}", markup=False)
    t0 = time.perf_counter()
    made = generate_dataset(name, out, force=force)
    err_console.print(f"done in {time.perf_counter() - t0:.1f} s", markup=False)
    rows = [[f, digest] for f, digest in made.files.items()]
    typer.echo(format_table(rows, ["file", "sha256"]))
    typer.echo(f"wrote {made.folder} (card: {made.folder / 'README.md'})")
