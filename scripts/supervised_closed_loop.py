"""Train the supervised baseline on several training distributions and score each on the benchmark.

    PYTHONPATH=src JAX_PLATFORMS=cpu python scripts/supervised_closed_loop.py \\
        --variants all --results results/estimators/supervised_closed_loop_variants.json \\
        --output docs/supervised_closed_loop.md

Every variant is a :class:`~wavefront_rl.estimators.supervised.SupervisedConfig` trained on the
nominal reference environment (21 modes at lambda/4, SNR 100, 4 steps) and scored through the
project's closed loop (:func:`~wavefront_rl.env.benchmark.benchmark_metrics`: the 100 benchmark
screens and the noise realisation every agent and estimator is scored on). Results are cached in
``--results`` (one entry per variant, written as soon as a variant is scored), so that a run
cut off resumes where it stopped and the table can be built in several sittings; ``--output``
gets the markdown table of every cached variant of the list, in the list's order (between the
lines ``BEGIN`` and ``END`` when the file has them, so that the prose around the table stays).
``--save-dir DIR`` also writes each trained network to ``DIR/NAME`` (not for git: a 256-wide
MLP is 1.6 MB). ``--quick`` divides every variant's samples by 1000 (a smoke test of the script).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax

from wavefront_rl.env.benchmark import benchmark_metrics
from wavefront_rl.env.params import EnvParams
from wavefront_rl.estimators.supervised import SupervisedConfig, train_supervised

M = 1_000_000
#: ``--output`` is rewritten between these lines only when it has them (the prose around stays).
BEGIN, END = "<!-- table: scripts/supervised_closed_loop.py -->", "<!-- /table -->"
#: name -> (what it tests, SupervisedConfig fields). Order: the table's.
VARIANTS = {
    "first_step_mlp64_2M": ("old training (first-step images), 2 M", dict(
        training_states="first_step", n_samples=2 * M)),
    "scaled_mlp64_2M": ("screens times U[0,1]", dict(training_states="scaled", n_samples=2 * M)),
    "closed_loop_mlp64_2M": ("DAgger on its own closed loop", dict(
        training_states="closed_loop", n_samples=2 * M)),
    "closed_loop_mlp256_2M": ("closed loop, MLP 256-256", dict(
        training_states="closed_loop", hidden_sizes=(256, 256), n_samples=2 * M)),
    "closed_loop_mlp64_sqrt_2M": ("closed loop, MLP 64-64, sqrt input", dict(
        training_states="closed_loop", input_transform="sqrt", n_samples=2 * M)),
    "closed_loop_mlp256_sqrt_2M": ("closed loop, MLP 256-256, sqrt input", dict(
        training_states="closed_loop", hidden_sizes=(256, 256), input_transform="sqrt",
        n_samples=2 * M)),
    "scaled_mlp256_2M": ("scaled, MLP 256-256", dict(
        training_states="scaled", hidden_sizes=(256, 256), n_samples=2 * M)),
    "closed_loop_mlp64_sqrt_relative_2M": ("closed loop, MLP 64-64, sqrt, relative loss", dict(
        training_states="closed_loop", input_transform="sqrt", loss="relative",
        n_samples=2 * M)),
    "mixed_mlp256_sqrt_2M": ("half closed loop, half scaled, MLP 256-256, sqrt", dict(
        training_states="mixed", hidden_sizes=(256, 256), input_transform="sqrt",
        n_samples=2 * M)),
    "closed_loop_cnn_2M": ("closed loop, CNN", dict(
        training_states="closed_loop", architecture="cnn", n_samples=2 * M)),
    "closed_loop_mlp256_sqrt_10M": ("closed loop, MLP 256-256, sqrt, 10 M", dict(
        training_states="closed_loop", hidden_sizes=(256, 256), input_transform="sqrt",
        n_samples=10 * M)),
    "mixed_mlp256_sqrt_10M": ("mixed, MLP 256-256, sqrt, 10 M", dict(
        training_states="mixed", hidden_sizes=(256, 256), input_transform="sqrt",
        n_samples=10 * M)),
}


def run_variant(name: str, fields: dict, env: EnvParams, quick: bool, save_dir: Path | None):
    fields = dict(fields)
    if quick:
        fields["n_samples"] = max(fields["n_samples"] // 1000, fields.get("batch_size", 1024))
    config = SupervisedConfig(**fields)
    t0 = time.perf_counter()
    est = train_supervised(env, config)
    jax.block_until_ready(est.params)
    train_s = time.perf_counter() - t0
    m = jax.jit(lambda: benchmark_metrics(est.policy(), env))()
    if save_dir is not None:
        est.save(save_dir / name)
    return {
        "config": {k: (list(v) if isinstance(v, tuple) else v)
                   for k, v in vars(config).items()},
        "sr_mean": float(m["bench_strehl_mean"]), "sr_median": float(m["bench_strehl_median"]),
        "sr_p25": float(m["bench_strehl_p25"]), "sr_p75": float(m["bench_strehl_p75"]),
        "residual_nm": float(m["bench_residual_rms_nm"]),
        "sr_per_step": [float(x) for x in m["bench_strehl_per_step"]],
        "final_loss": float(est.history[-1]), "n_samples": est.n_samples,
        "train_wall_s": train_s, "quick": quick,
    }


def table(results: dict, names) -> str:
    rows = ["| variant | what | SR mean | median | 25-75 % | residual nm | SR after steps 1-4 "
            "| final loss | samples | wall min |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for name in names:
        if name not in results:
            continue
        r = results[name]
        steps = " / ".join(f"{x:.3f}" for x in r["sr_per_step"][1:])
        rows.append(f"| `{name}` | {r['what']} | {r['sr_mean']:.4f} | {r['sr_median']:.4f} | "
                    f"{r['sr_p25']:.4f}-{r['sr_p75']:.4f} | {r['residual_nm']:.2f} | {steps} | "
                    f"{r['final_loss']:.2e} | {r['n_samples']:,} | {r['train_wall_s'] / 60:.1f} |")
    return "\n".join(rows)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--variants", default="all",
                    help=f"comma-separated subset of {', '.join(VARIANTS)}, or all")
    ap.add_argument("--results", type=Path, default=Path("results/estimators/supervised_closed_loop_variants.json"))
    ap.add_argument("--output", type=Path, help="markdown table of the cached variants")
    ap.add_argument("--save-dir", type=Path, help="write each trained network to DIR/NAME")
    ap.add_argument("--retrain", action="store_true", help="ignore cached results of the list")
    ap.add_argument("--quick", action="store_true", help="samples / 1000: a smoke test")
    args = ap.parse_args(argv)
    names = list(VARIANTS) if args.variants == "all" else args.variants.split(",")
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        ap.error(f"--variants: unknown {unknown}; known: {list(VARIANTS)}")
    results = json.loads(args.results.read_text()) if args.results.is_file() else {}
    env = EnvParams()  # the DM scale resolved to its number, as wavefront-rl compare trains
    env = env.replace(action_scale_nm=env.resolved_action_scale_nm)
    for name in names:
        if name in results and not args.retrain and results[name]["quick"] == args.quick:
            print(f"{name}: cached", flush=True)
            continue
        what, fields = VARIANTS[name]
        print(f"{name}: training ({what}) ...", flush=True)
        r = run_variant(name, fields, env, args.quick, args.save_dir)
        r["what"] = what
        results[name] = r
        args.results.parent.mkdir(parents=True, exist_ok=True)
        args.results.write_text(json.dumps(results, indent=1))
        print(f"{name}: SR {r['sr_mean']:.4f} (median {r['sr_median']:.4f}), residual "
              f"{r['residual_nm']:.2f} nm, {r['train_wall_s'] / 60:.1f} min", flush=True)
    text = table(results, names)
    print(text)
    if args.output:
        block = f"{BEGIN}\n{text}\n{END}"
        old = args.output.read_text() if args.output.is_file() else ""
        if BEGIN in old and END in old:  # keep the prose around the table
            new = old[:old.index(BEGIN)] + block + old[old.index(END) + len(END):]
        else:
            new = block + "\n"
        args.output.write_text(new)


if __name__ == "__main__":
    main()
