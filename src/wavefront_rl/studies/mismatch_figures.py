"""Figures and tables of the model-mismatch study, read from its JSON files only.

``zero_shot.json`` and ``finetune.json`` (:mod:`wavefront_rl.studies.model_mismatch`) become
``mismatch_zero_shot.png`` (SR against magnitude, one panel per perturbation, one line per
contender), ``mismatch_finetune.png`` (SR against bench frames, fine-tuned against from
scratch, one panel per bench) and Markdown tables.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Optional

#: How each contender that is not a committed agent run is named in the figures and tables; the
#: zero-shot agents are named by their agent (:func:`contender_label`).
LABELS = {"pd": "phase diversity (nominal model)", "pd_myopic": "myopic phase diversity",
          "supervised": "supervised (nominal, closed-loop states)",
          "naf_randomized": "NAF (randomised benches, zero-shot)"}


def contender_label(contender: str) -> str:
    """A contender's name in the figures and tables: :data:`LABELS`, or for the zero-shot
    agents (named by their agent in the study's files) ``"NAME (nominal, zero-shot)"``."""
    return LABELS.get(contender, f"{contender.upper()} (nominal, zero-shot)")


#: The zero-shot contenders drawn as horizontal lines on the fine-tuning figure.
ZERO_SHOT_LINES = ("pd", "naf")


def _load(path) -> Optional[dict]:
    """A study's JSON file, or ``None``; one marked partial (an interrupted study) is read,
    with a line on stderr that says so."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if isinstance(data, dict) and data.get("partial"):
        print(f"{path} is partial (its study was interrupted): the figures show the cases done "
              "so far; run the study again to complete it", file=sys.stderr)
    return data


def _magnitude_value(m) -> float:
    """A magnitude as one number: the x of a ``(dx, dy)`` offset, the value itself otherwise."""
    return float(m[0]) if isinstance(m, (list, tuple)) else float(m)


def zero_shot_series(data: dict) -> dict:
    """``{perturbation: {contender: [(magnitude, SR mean, residual nm)]}}``, the nominal case
    (magnitude 0, or the model's sampling 2 for ``sampling``) first in each."""
    nominal = {c["contender"]: c for c in data["cases"] if c["perturbation"] == "nominal"}
    out: dict = {}
    for c in data["cases"]:
        if c["perturbation"] in ("nominal", "realistic"):
            continue
        series = out.setdefault(c["perturbation"], {})
        if c["contender"] not in series and c["contender"] in nominal:
            n = nominal[c["contender"]]
            series[c["contender"]] = [(nominal_magnitude(c["perturbation"]), n["strehl_mean"],
                                       n["residual_nm_mean"])]
        series.setdefault(c["contender"], []).append(
            (_magnitude_value(c["magnitude"]), c["strehl_mean"], c["residual_nm_mean"]))
    return out


def nominal_magnitude(perturbation: str) -> float:
    """The magnitude at which a perturbation is none (the model's sampling for ``sampling``)."""
    return 2.0 if perturbation == "sampling" else 0.0


def below(points: list, nominal: float, threshold: float = 0.99) -> Optional[float]:
    """The magnitude nearest ``nominal`` at which the SR is below ``threshold`` (``None``:
    never, over the magnitudes studied)."""
    for m, sr, _ in sorted(points, key=lambda p: abs(p[0] - nominal)):
        if sr < threshold:
            return m
    return None


def zero_shot_table(data: dict) -> str:
    """Markdown: SR (residual nm) of every contender on every bench."""
    contenders = list(dict.fromkeys(c["contender"] for c in data["cases"]))
    lines = ["| bench | magnitude | " + " | ".join(contender_label(c) for c in contenders) + " |",
             "|---|---|" + "---|" * len(contenders)]
    rows: dict = {}
    for c in data["cases"]:
        rows.setdefault((c["perturbation"], json.dumps(c["magnitude"])), {})[c["contender"]] = c
    for (pert, mag), by in rows.items():
        cells = [f"{by[c]['strehl_mean']:.4f} ({by[c]['residual_nm_mean']:.1f} nm)" if c in by
                 else "-" for c in contenders]
        lines.append(f"| {pert} | {json.loads(mag) if mag != 'null' else '-'} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _by_seed(data: dict) -> dict:
    """``{(perturbation, magnitude json, frames, start): [case of each seed]}``."""
    rows: dict = {}
    for c in data["cases"]:
        key = (c["perturbation"], json.dumps(c["magnitude"]), c["frames"], c["start"])
        rows.setdefault(key, []).append(c)
    return rows


def _mean(cases: list, key: str = "strehl_mean") -> float:
    return sum(c[key] for c in cases) / len(cases)


def finetune_table(data: dict) -> str:
    """Markdown: SR after fine-tuning and from scratch, per bench and frame budget (the mean
    over the fine-tuning seeds run, each seed's value in brackets where there are several)."""
    lines = ["| bench | frames | fine-tuned SR | from scratch SR | fine-tuning wall time (s) |",
             "|---|---|---|---|---|"]
    by_seed = _by_seed(data)
    keys = sorted({k[:3] for k in by_seed})
    for pert, mag, frames in keys:
        cells = {}
        for start in ("pretrained", "scratch"):
            cases = sorted(by_seed.get((pert, mag, frames, start), []), key=lambda c: c["seed"])
            each = ", ".join(f"{c['strehl_mean']:.4f}" for c in cases)
            cells[start] = "-" if not cases else f"{_mean(cases):.4f}" + (
                "" if len(cases) == 1 else f" ({len(cases)} seeds: {each})")
        tuned = by_seed.get((pert, mag, frames, "pretrained"), [])
        wall = f"{_mean(tuned, 'train_s'):.0f}" if tuned else "-"
        magnitude = json.loads(mag) if mag != "null" else ""
        lines.append(f"| {pert} {magnitude} | {frames:,} | {cells['pretrained']} | "
                     f"{cells['scratch']} | {wall} |")
    return "\n".join(lines)


def steps_table(data: dict, steps=(1, 2, 4, 5, 6, 8)) -> str:
    """Markdown: the SR after each of ``steps`` closed-loop steps, per bench and contender, from
    ``longer_loops.json`` (:func:`~wavefront_rl.studies.model_mismatch.longer_loops`)."""
    steps = [k for k in steps if k <= data["episode_length"]]
    lines = ["| bench | contender | " + " | ".join(f"step {k}" for k in steps) + " |",
             "|---|---|" + "---|" * len(steps)]
    for c in data["cases"]:
        magnitude = "" if c["magnitude"] is None else f" {c['magnitude']}"
        name = contender_label(c["contender"])
        if c["contender"] == "naf_finetuned":
            name = f"NAF fine-tuned ({c['bench_frames']:,} bench frames)"
        cells = [f"{c['strehl_per_step'][k - 1]:.4f}" for k in steps]
        lines.append(f"| {c['perturbation']}{magnitude} | {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _colour(contender: str) -> str:
    """One colour per contender in every panel (matplotlib's cycle, in :data:`LABELS`' order)."""
    names = list(LABELS) + [contender]
    return f"C{names.index(contender) % 10}"


def plot_zero_shot(data: dict, path) -> Path:
    """SR against magnitude, one panel per perturbation, the 0.99 line dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = zero_shot_series(data)
    n = len(series)
    cols = 3
    fig, axes = plt.subplots(math.ceil(n / cols), cols, figsize=(12, 3.2 * math.ceil(n / cols)),
                             dpi=110, squeeze=False)
    for ax, (pert, by) in zip(axes.flat, series.items()):
        for name, pts in by.items():
            pts = sorted(pts)
            ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=contender_label(name),
                    color=_colour(name))
        ax.axhline(0.99, color="red", ls="--", lw=1)
        ax.set_title(pert, fontsize=10)
        ax.set_ylabel("bench true SR")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    handles = {}
    for ax in list(axes.flat)[:n]:  # every contender once, whichever panels it is in
        for h, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, h)
    axes.flat[0].legend(handles.values(), handles.keys(), fontsize=7, loc="lower left")
    fig.suptitle(f"Zero-shot on a bench that is not the model ({data['n_screens']} benchmark screens)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_finetune(data: dict, zero: Optional[dict], path) -> Path:
    """SR against bench frames (log x), fine-tuned and from scratch, one panel per bench; the
    zero-shot NAF agent and nominal phase diversity as horizontal lines where known."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    benches = list(dict.fromkeys((c["perturbation"], json.dumps(c["magnitude"])) for c in data["cases"]))
    cols = min(3, len(benches))
    rows = math.ceil(len(benches) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.4 * cols, 3.4 * rows), dpi=110, squeeze=False)
    for ax in list(axes.flat)[len(benches):]:
        ax.axis("off")
    for ax, (pert, mag) in zip(axes.flat, benches):
        for start, style in (("pretrained", "o-"), ("scratch", "s--")):
            pts = sorted((k[2], _mean(cases)) for k, cases in _by_seed(data).items()
                         if k[:2] == (pert, mag) and k[3] == start)  # mean over seeds
            if pts:
                ax.plot(*zip(*pts), style, label=f"NAF {start}")
        for c in (zero or {}).get("cases", []):
            if c["perturbation"] == pert and json.dumps(c["magnitude"]) == mag and c["contender"] in ZERO_SHOT_LINES:
                ax.axhline(c["strehl_mean"], ls=":", color="k" if c["contender"] == "pd" else "grey",
                           label=f"{contender_label(c['contender'])}: {c['strehl_mean']:.3f}")
        ax.axhline(0.99, color="red", ls="--", lw=1)
        ax.set_xscale("log")
        ax.set_xlabel("bench frames")
        ax.set_ylabel("bench true SR")
        ax.set_ylim(max(0.0, ax.get_ylim()[0]), 1.0)
        ax.set_title(f"{pert} {json.loads(mag) if mag != 'null' else ''}", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="center right")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def write_figures(folder, figures_dir) -> list[Path]:
    """Every figure the study's JSON files in ``folder`` allow, into ``figures_dir``."""
    folder, figures_dir = Path(folder), Path(figures_dir)
    figures_dir.mkdir(parents=True, exist_ok=True)
    zero, fine = _load(folder / "zero_shot.json"), _load(folder / "finetune.json")
    out = []
    if zero:
        out.append(plot_zero_shot(zero, figures_dir / "mismatch_zero_shot.png"))
    if fine:
        out.append(plot_finetune(fine, zero, figures_dir / "mismatch_finetune.png"))
    return out
