"""Time series of the best SEC agent, the best DDPG agent and the PI on the windows of a test case
(the paper's qualitative figures): one row of axes per controller, one column per window, every
tracked signal in its colour with its reference dotted in grey.

Input: `{label: trace DataFrame}` as `TestCase.run(..., trace=True)` records it (columns episode,
step and the flattened signals, e.g. v_d, v_ref_d), the tracked signals as (name, reference column,
unit) (e.g. a benchmark's `tracked_signals`; reference None for a signal without one, such as an
SEC integrator state), and `{window name: (start, stop)}`: reward indices
[start, stop) of the first episode, as `TestCase.windows`; trace step k is reward index k - 1.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import pandas as pd

from envs.errors import InputError
from reports.figures import CaptionedFigure, Figure

_SIGNAL_COLOURS = ("tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange")  # d, q, 0 as in the paper


def _fields(signal) -> tuple[str, str, str]:
    """(name, reference, unit) of a Signal object or a plain 3-tuple."""
    if hasattr(signal, "reference"):
        return signal.name, signal.reference, signal.unit
    name, reference, unit = signal
    return name, reference, unit


def window_rows(trace: pd.DataFrame, window: tuple[int, int]) -> pd.DataFrame:
    """The rows of the first episode whose reward index step - 1 is in [start, stop)."""
    start, stop = window
    if not 0 <= start < stop:
        raise InputError(f"window = {window}: need 0 <= start < stop")
    if "episode" in trace.columns:
        trace = trace[trace["episode"] == trace["episode"].min()]
    return trace[(trace["step"] > start) & (trace["step"] <= stop)]


def timeseries_figure(traces: Mapping[str, pd.DataFrame], signals: Sequence, windows: Mapping[str, tuple[int, int]],
                      *, title: str = "") -> CaptionedFigure:
    """Rows: controllers (in the order of `traces`), columns: windows; shared axes per unit."""
    signals = [_fields(s) for s in signals]
    if not traces or not signals or not windows:
        raise InputError("time series: need at least one trace, one signal and one window")
    units = {unit for _, _, unit in signals}
    if len(units) > 1:
        raise InputError(f"time series: signals of one figure share a unit; got {', '.join(sorted(units))}")
    for label, trace in traces.items():
        needed = {"step"} | {c for name, reference, _ in signals for c in (name, reference) if c is not None}
        absent = needed - set(trace.columns)
        if absent:
            raise InputError(f"trace of {label}: column(s) {', '.join(sorted(absent))} missing")
    # constrained, legend below the panels: above them it would overlap the title or a one-row figure's panel titles
    figure = Figure(figsize=(3.2 * len(windows), 2.2 * len(traces) + 0.6), layout="constrained")
    grid = figure.subplots(len(traces), len(windows), sharex="col", sharey=True, squeeze=False)
    for row, (label, trace) in enumerate(traces.items()):
        for column, (window_name, window) in enumerate(windows.items()):
            axes, rows = grid[row][column], window_rows(trace, window)
            if rows.empty:
                raise InputError(f"trace of {label} has no step in window {window_name} {window}")
            for j, (name, reference, unit) in enumerate(signals):
                if reference is not None:
                    axes.plot(rows["step"], rows[reference], color="grey", linestyle=":", linewidth=1,
                              label=f"{reference} (reference)")
                axes.plot(rows["step"], rows[name], color=_SIGNAL_COLOURS[j % len(_SIGNAL_COLOURS)],
                          linewidth=1, label=name)
            if row == 0:
                axes.set_title(window_name)
            if column == 0:
                axes.set_ylabel(f"{label}\n[{unit}]")
            if row == len(traces) - 1:
                axes.set_xlabel("step")
    lines = grid[0][0].get_lines()
    references = [line for line in lines if line.get_label().endswith("(reference)")]
    figure.legend(handles=[line for line in lines if line not in references] + references[:1],
                  labels=[name for name, _, _ in signals] + ["reference"] * bool(references),
                  loc="outside lower center",
                  ncol=len(signals) + 1, fontsize=8)
    if title:
        figure.suptitle(title)
    names = ", ".join(name for name, _, _ in signals)
    spans = ", ".join(f"{name} = steps {a + 1}..{b}" for name, (a, b) in windows.items())
    caption = (f"{names} of {', '.join(traces)} on the windows {spans} of the first test episode"
               + ("; references grey dotted." if any(r is not None for _, r, _ in signals) else "."))
    return CaptionedFigure(figure, caption)
