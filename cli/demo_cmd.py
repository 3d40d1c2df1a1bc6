"""``softarm demo``: simulate the three step experiments of 001 (§IV-B) and summarise them."""

from __future__ import annotations

import time
from typing import Annotated

import typer

from cli.app import app, err_console
from cli.inspect_cmd import format_table
from sysid.actuator import step_metrics
from sysid.errors import ParameterError
from sysid.params import arm_001
from sysid.simulate import SimResult, simulate, step_commands

__all__ = ["demo", "summary_rows"]


def summary_rows(amplitude: float, res: SimResult, t_change: float) -> list[list[str]]:
    """Per segment: final q [rad], the statics ``gain u / k`` [rad], their difference, rise time [s].

    ``t_change`` [s] is when the held command steps (the first command sample at or after the
    requested step time).
    """
    params = res.params
    expected = params.actuation.gain * amplitude / params.stiffness  # level plane: K q = alpha u
    rows = []
    for i in range(params.n_segments):
        q_final = float(res.q[-1, i])
        metrics = step_metrics(res.t, res.q[:, i], t_change, 0.0, float(expected[i]))
        err = 100.0 * (q_final - expected[i]) / expected[i] if expected[i] != 0 else float("nan")
        rows.append([f"{amplitude:g}", str(i + 1), f"{q_final:.5f}", f"{expected[i]:.5f}", f"{err:+.3f}",
                     f"{metrics.rise_time:.3f}"])
    return rows


@app.command("demo")
def demo(
    amplitude: Annotated[list[float] | None, typer.Option(
        "--amplitude", help="Step height in ticks of one experiment (repeat the option); default 300, 600, 900.")] = None,
    duration: Annotated[float, typer.Option("--duration", help="Length of each experiment in s.")] = 4.0,
    t_step: Annotated[float, typer.Option("--t-step", help="When the step is commanded, in s.")] = 0.5,
) -> None:
    """Simulate 001's five-segment arm for its all-actuator step experiments and print a summary."""
    amplitudes = list(amplitude) if amplitude else [300.0, 600.0, 900.0]
    params = arm_001()
    if duration <= t_step:
        raise ParameterError(f"--duration {duration} s must be longer than --t-step {t_step} s")
    if any(a == 0 for a in amplitudes):
        raise ParameterError("--amplitude: a 0-tick step does not move the arm; give a non-zero height")
    err_console.print("loading the compiled simulator", markup=False)
    t0 = time.perf_counter()
    simulate(params, *step_commands(1.0, t_step=0.01, duration=0.05, m=params.n_actuators))
    err_console.print(f"ready in {time.perf_counter() - t0:.2f} s", markup=False)
    rows: list[list[str]] = []
    timing: list[list[str]] = []
    for amp in amplitudes:
        err_console.print(f"simulating a {amp:g}-tick step on all actuators for {duration:g} s", markup=False)
        t_u, u = step_commands(amp, t_step=t_step, duration=duration, m=params.n_actuators)
        t0 = time.perf_counter()
        res = simulate(params, t_u, u)
        wall = time.perf_counter() - t0
        t_change = float(t_u[u[:, 0] != u[0, 0]][0])
        rows += summary_rows(amp, res, t_change)
        timing.append([f"{amp:g}", str(res.stats["steps"]), str(res.stats["rejected"]), f"{wall * 1e3:.1f}"])
    typer.echo(f"{params.name}: step experiments of 001 §IV-B (level plane, steps at {t_step:g} s)")
    typer.echo(format_table(rows, ["ticks", "segment", "q_final_rad", "gain_u_over_k_rad", "diff_%",
                                   "rise_time_s"]))
    typer.echo("")
    typer.echo(format_table(timing, ["ticks", "steps", "rejected", "wall_ms"]))
