"""The model-mismatch study (docs/model_mismatch.md): zero-shot contenders on every bench, then
the NAF agent fine-tuned on chosen benches with bench-frame budgets, against training from
scratch with the same budgets.

    python scripts/model_mismatch_study.py zero_shot --screens 50 --pd-starts 4
    python scripts/model_mismatch_study.py zero_shot --only supervised --screens 50
    python scripts/model_mismatch_study.py contender pd_myopic --bench defocus_error=0.1 --bench sampling=2.1
    python scripts/model_mismatch_study.py finetune --bench defocus_error=0.1 --frames 1000,10000,35500
    python scripts/model_mismatch_study.py longer_loops --run results/agents/finetuned/RUN --steps 8
    python scripts/model_mismatch_study.py randomized --total-steps 1000000

Results are written to results/model_mismatch/ (JSON, appended as each case finishes).
"""

from __future__ import annotations

import argparse
import ast
import time
from pathlib import Path

import jax

from wavefront_rl.studies import model_mismatch as mm

RESULTS = Path("results")
OUT = RESULTS / "sweeps" / "model_mismatch"


def _bench_arg(text: str):
    name, _, value = text.partition("=")
    return name, (ast.literal_eval(value) if value else None)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stage", choices=("zero_shot", "contender", "finetune", "longer_loops",
                                      "randomized"))
    ap.add_argument("--run", action="append", default=[], type=Path,
                    help="longer_loops: a fine-tuned run directory (repeat)")
    ap.add_argument("--steps", type=int, default=8, help="longer_loops: closed-loop steps")
    ap.add_argument("--total-steps", type=int, default=1_000_000,
                    help="randomized: training steps of the agent on the randomised bank")
    ap.add_argument("contender", nargs="?", help="contender of the 'contender' stage (pd_myopic, ...)")
    ap.add_argument("--only", help="zero_shot: evaluate only this contender, keep the others' cases")
    ap.add_argument("--screens", type=int, default=50)
    ap.add_argument("--pd-starts", type=int, default=4)
    ap.add_argument("--bench", action="append", default=[], help="NAME=MAGNITUDE (finetune)")
    ap.add_argument("--frames", default="1000,10000,35500")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scratch", action="store_true", help="also train from scratch on the bench")
    ap.add_argument("--name", help="JSON file name of the results (finetune: finetune, "
                    "longer_loops: longer_loops)")
    ap.add_argument("--save-runs", type=Path, help="finetune: also write each fine-tuned agent as "
                    "a run directory under this folder (e.g. results/agents/finetuned)")
    args = ap.parse_args()
    t = time.perf_counter()
    if args.stage == "zero_shot":
        mm.zero_shot(RESULTS, OUT, pd_starts=args.pd_starts, n_screens=args.screens,
                     only=(args.only,) if args.only else None)
    elif args.stage == "contender":
        mm.zero_shot_on(RESULTS, OUT, args.contender, [_bench_arg(b) for b in args.bench],
                        args.pd_starts, args.screens)
    elif args.stage == "randomized":  # NAF trained on a bank of randomised benches
        from wavefront_rl.runs import rundir, trainer

        cfg = mm.randomized_config(RESULTS, total_steps=args.total_steps)
        out = RESULTS / mm.RANDOMIZED_RUN
        rundir.prepare_run_dir(out, cfg)
        trainer.train_run(cfg, out)
    elif args.stage == "longer_loops":
        mm.longer_loops(RESULTS, OUT, args.run, args.steps, args.pd_starts, args.screens,
                        name=args.name or "longer_loops")
    else:
        mm.finetune_study(RESULTS, OUT, [_bench_arg(b) for b in args.bench],
                          [int(f) for f in args.frames.split(",")], args.screens, args.seed,
                          args.scratch, name=args.name or "finetune", save_runs=args.save_runs)
    print(f"done in {time.perf_counter() - t:.0f} s")


if __name__ == "__main__":
    jax.config.update("jax_platforms", "cpu")
    main()
