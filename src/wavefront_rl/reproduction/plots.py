"""Figures of the reproduction report (paper section 5), in the paper's style.

Every figure function saves a PNG (matplotlib, Agg), axes labelled with units, 25-75 % bands or
error bars, the optimal performance or the limit as red dashed lines, and returns its path, or
``None`` when there is nothing on disk to plot yet. What they plot comes from
:mod:`~wavefront_rl.reproduction.readers` (which alone knows the files' layouts).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Optional

import numpy as np

from .catalogue import LAMBDA_NM, TABLE_OK_SR, sr_verdict
from .readers import (TABLE_LENGTHS, RunData, Unreadable, analysis_data, crossover_snr, limit_stats,
                      longer_episode_series, msteps, pixel_snr_examples, pixel_snr_stats, pv_table,
                      read_run, rms_generalisation_series, snr_generalisation_series)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path)
    _plt().close(fig)
    return path


def _curve_label(run: RunData, label: str) -> str:
    """``"label, 2 seeds"``, plus ``" (4.88 M of 10 M steps)"`` for a run not at its end."""
    label = f"{label}, {run.n_seeds} seed{'s' if run.n_seeds != 1 else ''}"
    if not run.complete:
        label += f" ({msteps(run.steps_done)} of {msteps(run.total_steps)} steps)"
    return label


def _plot_run(ax, run: RunData, label: str, color=None):
    x, mean, p25, p75 = run.band()
    line, = ax.plot(x, mean, lw=1.4, color=color, label=_curve_label(run, label))
    if run.n_seeds > 1:
        ax.fill_between(x, p25, p75, alpha=0.25, color=line.get_color(), lw=0)
    return line


def _strehl_axes(ax, xlabel: str, ylabel: str, title: str, title_size: float = 10,
                 x_from_zero: bool = True):
    """The axes every Strehl-ratio figure shares: SR from 0 to 1.02, grid, legend at the lower
    right (where a rising curve leaves room)."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_ylim(0, 1.02)
    if x_from_zero:
        ax.set_xlim(left=0)
    ax.grid(alpha=0.3, which="both")
    ax.set_title(title, fontsize=title_size)
    ax.legend(loc="lower right", fontsize=8)


def _curve_axes(ax, title: str):
    from matplotlib.ticker import FuncFormatter

    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1e6:g}"))
    _strehl_axes(ax, "training time steps (millions)", "mean end-of-episode Strehl ratio (benchmark)",
                 title)


def learning_curves(results_dir, runs, path, title: str = "", optimal: Optional[float] = 1.0,
                    ordered: bool = False) -> Optional[Path]:
    """Mean benchmark SR across seeds against steps, 25-75 % band across seeds, for each
    ``(run_name, label)`` present in ``results_dir`` (others skipped; a run not at its full
    length is marked "(x M of 10 M steps)"); ``None`` when none is present.

    ``ordered``: the runs are values of one ordered axis (episode lengths 4 to 10), so they are
    coloured along a sequential colour map in the order given, dark to light, instead of the
    default cycle: a reader sees the order without matching seven colours to the legend."""
    data = [(read_run(results_dir, name), label) for name, label in runs]
    data = [(r, label) for r, label in data if r is not None]
    if not data:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    # viridis stops at 0.85: its last yellows are hard to see on white
    colours = plt.cm.viridis(np.linspace(0.0, 0.85, len(data))) if ordered else [None] * len(data)
    for (run, label), colour in zip(data, colours):
        _plot_run(ax, run, label, colour)
    if optimal is not None:
        ax.axhline(optimal, color="red", ls="--", lw=1, label="optimal")
    ax.text(0.01, 0.01, "bands: 25-75 % across seeds", transform=ax.transAxes, fontsize=7, color="0.4")
    _curve_axes(ax, title)
    return _save(fig, path)


def _errorbar(ax, points, label, key="mean", marker="o"):
    x = np.array([p[0] for p in points if key in p[1]])
    y = np.array([p[1][key] for p in points if key in p[1]])
    lo = np.array([p[1].get("p25", p[1][key]) for p in points if key in p[1]])
    hi = np.array([p[1].get("p75", p[1][key]) for p in points if key in p[1]])
    yerr = np.vstack([np.clip(y - lo, 0, None), np.clip(hi - y, 0, None)])
    return ax.errorbar(x, y, yerr=yerr, marker=marker, ms=4, capsize=3, lw=1.4, label=label)


def sr_vs_rms(rms_json, path, results_dir=None) -> Optional[Path]:
    """Mean end-of-episode SR of each trained agent against the test RMS (nm), error bars 25-75 %
    over the test screens; the agents' training RMS marked (from their run's ``config.toml``
    when ``results_dir`` is given). ``None`` when the analysis is absent."""
    data = analysis_data(rms_json)
    if data is None:
        return None
    series = rms_generalisation_series(data)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    for name, s in series.items():
        train = s["train"]
        run = read_run(results_dir, name) if results_dir is not None else None
        if run is not None and run.env("rms_nm") is not None:
            train = run.env("rms_nm")
        label = s["label"] + (f" (trained at {train:.0f} nm)" if isinstance(train, (int, float)) else "")
        if run is not None and not run.complete:
            label += f" ({msteps(run.steps_done)} of {msteps(run.total_steps)} steps)"
        bar = _errorbar(ax, s["points"], label)
        if isinstance(train, (int, float)):
            ax.axvline(train, color=bar[0].get_color(), ls=":", lw=1)
    ax.axhline(1.0, color="red", ls="--", lw=1, label="optimal")
    ax.set_xlabel("test RMS wavefront error (nm)")
    ax.set_ylabel("mean end-of-episode Strehl ratio")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    secondary = ax.secondary_xaxis("top")
    ticks = [LAMBDA_NM / k for k in (8, 6, 5, 4, 3)]
    secondary.set_xticks(ticks, [f"λ/{k}" for k in (8, 6, 5, 4, 3)])
    ax.set_title("Generalisation to other aberration levels (error bars: 25-75 % of screens)", fontsize=10)
    ax.legend(loc="lower left", fontsize=8)
    return _save(fig, path)


def sr_vs_snr(snr_json, path) -> Optional[Path]:
    """Mean SR after correction against the test SNR (log x), error bars 25-75 %, for the agents
    of ``snr_generalisation.json``; the crossover SNR dotted. ``None`` when absent."""
    data = analysis_data(snr_json)
    if data is None:
        return None
    series = snr_generalisation_series(data)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    for name, s in series.items():
        pts = [p for p in s["points"] if math.isfinite(p[0]) and p[0] > 0]
        if pts:
            _errorbar(ax, pts, s["label"])
    c = crossover_snr(data)
    if c is not None:
        ax.axvline(c, color="0.3", ls=":", lw=1, label=f"crossover SNR {c:.3g} (paper about 20)")
    ax.axhline(1.0, color="red", ls="--", lw=1, label="optimal")
    ax.set_xscale("log")
    _strehl_axes(ax, "test SNR (peak pixel, no aberration)", "mean end-of-episode Strehl ratio",
                 "Generalisation to other noise levels (error bars: 25-75 % of episodes)",
                 x_from_zero=False)
    return _save(fig, path)



def per_step_curves(longer_json, path, relabel: Optional[dict] = None,
                    title: str = "Agents run past their training length (ringed; dashed beyond)",
                    only: Optional[tuple] = None) -> Optional[Path]:
    """Mean SR after each step of agents run for more steps than they were trained for
    (``longer_episodes.json``): solid up to the trained length (ringed), dashed beyond it, and
    each run's ``limit_strehl`` mean (a perfect DM on its modes) dotted; ``relabel``
    ``{run: label}`` overrides the analysis's labels; ``only``: the runs drawn (default all).
    ``None`` when absent."""
    data = analysis_data(longer_json)
    series = longer_episode_series(data) if data is not None else {}
    if only is not None:
        series = {k: v for k, v in series.items() if k in only}
    if not series:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    for name, s in series.items():
        x = np.array([p[0] for p in s["points"]])
        y = np.array([p[1] for p in s["points"]])
        n = s["trained_length"] if isinstance(s["trained_length"], int) else int(x.max())
        label = (relabel or {}).get(name, s["label"])
        line, = ax.plot(x[x <= n], y[x <= n], marker="o", ms=3, lw=1.4, label=label)
        ax.plot(x[x >= n], y[x >= n], marker="o", ms=3, lw=1.2, ls="--", color=line.get_color())
        ax.plot([n], y[x == n], marker="o", ms=9, mfc="none", color=line.get_color())
        limit = (data["runs"][name].get("limit_strehl") or {}).get("mean")
        if isinstance(limit, (int, float)):
            ax.axhline(limit, color=line.get_color(), ls=":", lw=1.2,
                       label=f"limit of the same screens (controllable modes removed): {limit:.3f}")
    ax.axhline(1.0, color="red", ls="--", lw=1)
    _strehl_axes(ax, "step of the test episode (0: before correction)",
                 "mean Strehl ratio after the step (noise-free)", title, title_size=9)
    return _save(fig, path)


def uncontrolled_curve(results_dir, limit_json, path, run_name: str = "uncontrolled_modes",
                       label: str = "27 modes, 21 controlled") -> Optional[Path]:
    """The learning curve of the uncontrolled-modes run with the limit SR (median, red dashed)
    and its 25-75 % band over the benchmark screens. ``None`` when neither is on disk."""
    run = read_run(results_dir, run_name)
    data = analysis_data(limit_json)
    limit = limit_stats(data) if data is not None else None
    if run is None and limit is None:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    if run is not None:
        _plot_run(ax, run, label)
    if limit is not None:
        centre = limit.get("median", limit.get("mean"))
        ax.axhline(centre, color="red", ls="--", lw=1,
                   label=f"limit, first 21 modes removed: median {centre:.3f} (paper 0.72)")
        if "p25" in limit and "p75" in limit:
            ax.axhspan(limit["p25"], limit["p75"], color="red", alpha=0.12, lw=0,
                       label="limit 25-75 % of benchmark screens")
    _curve_axes(ax, "Uncontrollable modes: 27 aberrated, 21 controlled")
    if run is None:
        ax.text(0.5, 0.5, "run not trained yet", transform=ax.transAxes, ha="center", color="0.4")
    return _save(fig, path)


def pv_table_grid(pv_json, path, results_dir=None, rms_values=()) -> Optional[Path]:
    """The episode-length table as a grid: rows RMS (nm), columns episode length 1-10; green OK
    (final mean SR > 0.95), red X, grey not run (amber: still training), the final SR written in
    each cell, the paper's rule (minimum length = max peak-to-valley wrappings + 1) outlined in
    black. In a row whose shortest OK length is known, the untested cells are hashed green
    (longer: likely OK) or red (shorter: likely X), as the paper's N/T cells. Cells come from the run directories when ``results_dir`` is given (:func:`~wavefront_rl.reproduction.readers.pv_table`).
    ``None`` when there is no row."""
    rows = pv_table(pv_json, results_dir, rms_values)
    if not any(r["cells"] or r["paper_min_length"] is not None for r in rows):
        return None
    from matplotlib.patches import Patch, Rectangle

    plt = _plt()
    n_rows, lengths = len(rows), TABLE_LENGTHS
    fig, ax = plt.subplots(figsize=(7.6, 0.55 * n_rows + 1.8), dpi=120)
    colours = {"OK": "#66bb6a", "X": "#e53935", "running": "#ffb74d", None: "#d9d9d9"}
    from .catalogue import table_boundary

    for i, row in enumerate(rows):
        known = {n: v for n, (_, v) in row["cells"].items() if v in ("OK", "X")}
        boundary, status = table_boundary(known, lengths)
        for j, n in enumerate(lengths):
            sr, verdict = row["cells"].get(n, (None, None))
            v = verdict if verdict in ("OK", "X", "running") else (
                None if sr is None else sr_verdict(sr))
            likely = None  # an untested cell of a decided row, as the paper's hashed N/T cells
            if v is None and status == "found":
                likely = "OK" if n > boundary else "X"
            elif v is None and status == "none":
                likely = "X"
            if likely is not None:
                ax.add_patch(Rectangle((j, i), 1, 1, facecolor="white", edgecolor=colours[likely],
                                       hatch="///", lw=0, alpha=0.8))
            else:
                ax.add_patch(Rectangle((j, i), 1, 1, facecolor=colours[v], edgecolor="white", lw=1.5,
                                       alpha=0.55 if v == "X" else 1.0))
            text = "N/T" if v is None and sr is None else (
                f"{'OK' if v == 'OK' else 'X' if v == 'X' else '…'}\n{sr:.2f}" if sr is not None else v)
            early = row.get("stopped_early", {}).get(n)
            if early is not None and sr is not None:
                text += f"\n@{early / 1e6:.0f} M"
            ax.text(j + 0.5, i + 0.5, text, ha="center", va="center", fontsize=7)
        rule = row["paper_min_length"]
        if rule is not None and rule in lengths:
            ax.add_patch(Rectangle((lengths.index(rule), i), 1, 1, fill=False, edgecolor="black", lw=2.2))
    ax.set_xlim(0, len(lengths))
    ax.set_ylim(n_rows, 0)
    ax.set_xticks(np.arange(len(lengths)) + 0.5, [str(n) for n in lengths])
    labels = []
    for row in rows:
        s = f"{row['rms_nm']:g} nm"
        if row["max_wrappings"] is not None:
            s += f"\n(max {row['max_wrappings']} wrap{'s' if row['max_wrappings'] != 1 else ''})"
        labels.append(s)
    ax.set_yticks(np.arange(n_rows) + 0.5, labels, fontsize=8)
    ax.set_xlabel("episode length (time steps per episode)")
    ax.set_ylabel("RMS wavefront error")
    ax.tick_params(length=0)
    for s in ax.spines.values():
        s.set_visible(False)
    handles = [Patch(facecolor=colours["OK"], label=f"OK: final SR > {TABLE_OK_SR}"),
               Patch(facecolor=colours["X"], alpha=0.55, label=f"X: final SR <= {TABLE_OK_SR}"),
               Patch(facecolor=colours["running"], label="still training"),
               Patch(facecolor=colours[None], label="not run (N/T)"),
               Patch(facecolor="white", edgecolor=colours["OK"], hatch="///",
                     label="N/T, likely OK (longer than an OK)"),
               Patch(facecolor="white", edgecolor=colours["X"], hatch="///",
                     label="N/T, likely X (shorter than an X)"),
               Patch(facecolor="white", label="@N M: stopped at N M steps, verdict clear"),
               Patch(facecolor="white", edgecolor="black", lw=2, label="paper's rule: max wrappings + 1")]
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.12 - 0.4 / max(n_rows, 1)),
              ncol=3, fontsize=7, frameon=False)
    ax.set_title("Episode length needed against aberration level (final mean benchmark SR)", fontsize=10)
    return _save(fig, path)


def observation_examples(pixel_json, path, snrs=(10, 30, 100, 300, 1000)) -> Optional[Path]:
    """The phase map (rad) of one screen with its two noise-free images, and its in-focus and
    diversity observations at each SNR of ``snrs`` (those present). ``None`` when absent."""
    data = analysis_data(pixel_json)
    if data is None:
        return None
    ex = pixel_snr_examples(data)
    stats = {}
    try:
        stats = {x: s for x, s in pixel_snr_stats(data)}
    except Unreadable:
        pass
    present = [s for s in snrs if any(abs(k - s) < 1e-6 * s for k in ex["snr"])]
    pairs = [next(v for k, v in ex["snr"].items() if abs(k - s) < 1e-6 * s) for s in present]
    cols = [("noise-free", ex["noise_free"])] if ex["noise_free"] is not None else []
    for s, pair in zip(present, pairs):
        title = f"SNR {s:g}"
        st = next((v for k, v in stats.items() if abs(k - s) < 1e-6 * s), None)
        if st and "median" in st:
            title += f"\n(max pixel SNR {st['median']:.3g})"
        cols.append((title, pair))
    n = len(cols) + (1 if ex["phase"] is not None else 0)
    if n == 0:
        return None
    plt = _plt()
    fig = plt.figure(figsize=(1.75 * n + 0.6, 4.1), dpi=120)
    gs = fig.add_gridspec(2, n)
    c0 = 0
    if ex["phase"] is not None:
        ax = fig.add_subplot(gs[:, 0])
        phase = ex["phase"]
        vmax = float(np.nanmax(np.abs(phase))) or 1.0
        im = ax.imshow(phase, cmap="RdBu_r", vmin=-vmax, vmax=vmax)
        bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
        bar.set_label("phase (rad)", fontsize=8)
        bar.ax.tick_params(labelsize=7)
        ax.set_title("entrance phase", fontsize=8)
        ax.set_xticks([]), ax.set_yticks([])
        c0 = 1
    for j, (title, (focus, div)) in enumerate(cols):
        for i, (img, name) in enumerate(((focus, "in focus"), (div, "diversity"))):
            ax = fig.add_subplot(gs[i, c0 + j])
            ax.imshow(img, cmap="inferno")
            ax.set_xticks([]), ax.set_yticks([])
            if i == 0:
                ax.set_title(title, fontsize=8)
            if j == 0:
                ax.set_ylabel(name, fontsize=8)
    fig.suptitle("Observations of one screen (16x16 pixels, each image on its own scale)", fontsize=9)
    return _save(fig, path)
