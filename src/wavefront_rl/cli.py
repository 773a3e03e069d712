"""Command line: ``wavefront-rl train``, ``evaluate``, ``compare``, ``sweep``, ``report``,
``bench serve`` and ``correct``.

Examples::

    wavefront-rl train                                   # the paper's reference case, 10 M steps
    wavefront-rl train --config quick --output runs/quick
    wavefront-rl train --seeds 0,1,2,3,4 --total-steps 2000000 --set snr=30 --set ppo.gamma=0.5
    wavefront-rl train --resume runs/reference
    wavefront-rl train --agent naf --seeds 0,1,2         # off-policy, 1 M steps (docs/agents.md)
    wavefront-rl evaluate runs/reference --rms-nm 166 --screens 1000 --output eval.json
    wavefront-rl compare results/reference --estimators pd,linear,supervised,oracle --output comparison
    wavefront-rl sweep --list
    wavefront-rl sweep snr --quick                       # smoke test of the paper's section 5.5
    wavefront-rl sweep episode_length                    # train what results/ lacks, resume the rest
    wavefront-rl bench serve --config quick --address tcp://*:5555     # a simulated testbed
    wavefront-rl correct runs/quick --bench tcp://127.0.0.1:5555 --frames 20 --log frames.h5
    wavefront-rl train --agent naf --config quick --bench tcp://127.0.0.1:5555 --total-steps 20000
    wavefront-rl train --resume runs/quick-naf-bench --bench tcp://127.0.0.1:5555
    wavefront-rl train --bench tcp://127.0.0.1:5555 --init-from results/agents/naf --total-steps 2000
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from pathlib import Path

from . import agents
from .runs.config import ConfigError, named_configs, read_config_file, resolve


def _seeds(text: str) -> list[int]:
    try:
        return [int(s) for s in text.split(",") if s.strip() != ""]
    except ValueError:
        raise argparse.ArgumentTypeError(f"seeds must be comma-separated integers, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="wavefront-rl", description="Focal-plane wavefront correction with RL.")
    sub = ap.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train an agent (PPO by default, or --agent td3|sac|naf) on "
                                     "the paper's reference case or another configuration")
    t.add_argument("--config",
                   help=f"named config ({', '.join(named_configs())}) or a .toml path; default reference")
    t.add_argument("--agent", choices=agents.names(),
                   help="the agent to train (default: the config's, else ppo; docs/agents.md)")
    t.add_argument("--total-steps", type=int, help="environment steps per seed (overrides total_timesteps)")
    g = t.add_mutually_exclusive_group()
    g.add_argument("--seed", type=int, help="a single seed")
    g.add_argument("--seeds", type=_seeds, help="comma-separated seeds trained together, e.g. 0,1,2,3,4")
    t.add_argument("--output", type=Path, help="run directory (default runs/<config name>)")
    t.add_argument("--resume", type=Path, metavar="DIR", help="continue the run in DIR from its checkpoint")
    t.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override any [env] parameter or one of the agent's ([ppo] or [offpolicy]), "
                        "e.g. --set snr=30 --set ppo.gamma=0.5")
    t.add_argument("--stop-at-steps", type=int, metavar="N",
                   help="stop (resumable) once N steps per seed are done; the learning-rate "
                        "schedule still runs to --total-steps")
    t.add_argument("--checkpoint-every", type=int,
                   help="updates between checkpoints (default 25; on --resume the run's own value); "
                        "a checkpoint is also written every minute")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.add_argument("--tensorboard", action="store_true",
                   help="also log TensorBoard scalars to OUTPUT/tensorboard (needs tensorboardX)")
    t.add_argument("--bench", metavar="ADDRESS",
                   help="train frame by frame through a bench server (an off-policy agent, one "
                        "seed; docs/testbed.md), e.g. tcp://127.0.0.1:5555; with --resume DIR, "
                        "continue the bench run in DIR")
    t.add_argument("--init-from", type=Path, metavar="RUN",
                   help="with --bench: start from the parameters of the trained run RUN (its "
                        "configuration too, unless --config is given; change it with --set) "
                        "to fine-tune it on the bench")
    t.add_argument("--init-seed-index", type=int, metavar="I",
                   help="with --init-from: which seed of RUN, by position (default 0)")
    t.add_argument("--checkpoint-frames", type=int, metavar="N",
                   help="with --bench: frames between checkpoints (default 2000; on --resume the "
                        "run's own value); a checkpoint is also written every minute")
    t.add_argument("--timeout-s", type=float,
                   help="with --bench: reply timeout of each request, s (default 1)")
    e = sub.add_parser("evaluate", help="score a trained run on the benchmark or fresh screens")
    e.add_argument("run_dir", type=Path)
    e.add_argument("--screens", type=int, help="N fresh screens instead of the 100 benchmark screens")
    e.add_argument("--seed", type=int, default=0, help="seed of the fresh screens and their noise")
    e.add_argument("--rms-nm", type=float, help="evaluate at another aberration RMS (trained action scale kept)")
    e.add_argument("--snr", type=str, help="evaluate at another SNR ('none' for noise-free)")
    e.add_argument("--episode-length", type=int, help="evaluate with another episode length")
    e.add_argument("--output", type=Path, help="JSON file to write (default RUN_DIR/evaluation.json)")
    c = sub.add_parser("compare", help="agents and baselines (phase diversity, linear, supervised, oracle) "
                                       "on the same screens and noise")
    c.add_argument("run_dirs", type=Path, nargs="*", metavar="RUN_DIR", help="trained runs to include")
    c.add_argument("--estimators", default="pd,linear,oracle",
                   help="comma-separated subset of pd,pd_myopic,linear,supervised,supervised_cnn,oracle "
                        "(default pd,linear,oracle; 'none' for agents only)")
    c.add_argument("--screens", type=int, help="N fresh screens instead of the 100 benchmark screens")
    c.add_argument("--seed", type=int, default=0, help="seed of the fresh screens and their noise")
    c.add_argument("--rms-nm", type=float, help="aberration RMS (agents keep their trained action scale)")
    c.add_argument("--snr", type=str, help="SNR of the comparison ('none' for noise-free)")
    c.add_argument("--n-modes", type=int, help="aberrated modes (>= the controlled ones)")
    c.add_argument("--snr-sweep", type=str, metavar="S1,S2,..",
                   help="also evaluate every method at these SNRs (e.g. 10,30,100,300,1000) for snr_sweep.png")
    c.add_argument("--supervised-samples", type=int, default=10_000_000,
                   help="environment samples of the supervised networks (default 10 M, as the agent)")
    c.add_argument("--supervised-cnn-samples", type=int,
                   help="environment samples of the supervised CNN (default: --supervised-samples)")
    c.add_argument("--pd-starts", type=int, help="starting points of phase diversity (default 32)")
    c.add_argument("--output", type=Path, default=Path("comparison"), help="output folder (default comparison/)")
    c.add_argument("--no-progress", action="store_true")
    w = sub.add_parser("sweep", help="run one of the paper's experiments as a named sweep "
                                     "(--list shows them)")
    w.add_argument("name", nargs="?", help="sweep name (see --list)")
    w.add_argument("--list", action="store_true", help="list the sweeps and their runs")
    w.add_argument("--seeds", type=_seeds, help="seeds of every run (default: each run's own)")
    w.add_argument("--total-steps", type=int, help="environment steps per seed of every run")
    w.add_argument("--quick", action="store_true",
                   help="minutes-long profile of the sweep (tiny buffers, 1 seed, 2 updates per run)")
    w.add_argument("--output", type=Path,
                   help="results folder, one sub-folder per run (default results/, "
                        "runs/quick/ with --quick)")
    w.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="run the programs here (default) or as Ray tasks (pip install 'wavefront-rl[ray]')")
    w.add_argument("--address", help="Ray cluster address (default: a local Ray)")
    w.add_argument("--stop-at-steps", type=int, metavar="N",
                   help="stop every run once N steps per seed are done (resumable: run the sweep "
                        "again to go on); the learning-rate schedules still run to their full length")
    w.add_argument("--all-runs", action="store_true",
                   help="train every run, not only those the sweep needs now (pv_table trains "
                        "the cells that decide each row's shortest OK length first)")
    w.add_argument("--no-early-stop", action="store_true",
                   help="train every run to its end, also those a sweep's early-stop rule "
                        "stopped once their verdict was clear (pv_table)")
    w.add_argument("--dry-run", action="store_true", help="show what would be trained, train nothing")
    w.add_argument("--no-analyses", action="store_true", help="train only, skip the sweep's analyses")
    w.add_argument("--no-progress", action="store_true")
    r = sub.add_parser("report", help="the paper's section-5 claims against a results folder: "
                                      "Markdown with a claims table and figures")
    r.add_argument("results_dir", nargs="?", type=Path, default=Path("results"), metavar="RESULTS_DIR",
                   help="folder of run directories and sweeps/ analyses (default results/)")
    r.add_argument("--output", type=Path, default=Path("docs/reproduction.md"),
                   help="Markdown file to write (default docs/reproduction.md)")
    r.add_argument("--figures", type=Path,
                   help="folder of the PNGs (default figures/reproduction/ next to --output)")
    b = sub.add_parser("bench", help="a testbed in the loop (docs/testbed.md)")
    bsub = b.add_subparsers(dest="bench_command", required=True)
    s = bsub.add_parser("serve", help="serve the simulated bench over ZeroMQ until Ctrl-C / SIGTERM")
    s.add_argument("--config", help="named config or .toml whose [env] is the simulated bench "
                                    "(default reference)")
    s.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override an [env] parameter of the bench, e.g. --set snr=30")
    s.add_argument("--address", default="tcp://*:5555", help="ZeroMQ endpoint to bind (default tcp://*:5555)")
    s.add_argument("--seed", type=int, default=0, help="seed of the aberration screen and the noise")
    s.add_argument("--watchdog-s", type=float, default=2.0,
                   help="flatten the DM after this many seconds without a request from the "
                        "controlling client (default 2)")
    s.add_argument("--frame-rate-hz", type=float, help="pace frames at this rate (default: unpaced)")
    s.add_argument("--latency-s", type=float, default=0.0, help="DM latency, s (default 0)")
    s.add_argument("--allow-faults", action="store_true",
                   help="accept inject_fault requests (dropped, saturated frames, a stuck mode)")
    k = sub.add_parser("correct", help="close the loop on a bench with a trained policy")
    k.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    k.add_argument("--bench", required=True, metavar="ADDRESS", help="bench server, e.g. tcp://host:5555")
    k.add_argument("--frames", type=int, default=20, help="corrections to make (default 20)")
    k.add_argument("--log", type=Path, help="HDF5 frame log to write (appended to if it exists)")
    k.add_argument("--seed-index", type=int, default=0, help="which seed's policy of the run (default 0)")
    k.add_argument("--timeout-s", type=float, default=1.0, help="reply timeout, s (default 1)")
    k.add_argument("--slew-nm", type=float, help="safety slew limit, nm RMS per step (default none)")
    k.add_argument("--no-progress", action="store_true")
    return ap


def _named_sweeps() -> dict:
    """``{name: (Sweep, analyse)}``: the paper's sweeps and the project's own studies."""
    from .reproduction import catalogue
    from .reproduction.analyses import run_analyses
    from .studies import dm_scaling, model_mismatch

    named = {name: (s, run_analyses) for name, s in catalogue.SWEEPS.items()}
    named[model_mismatch.SWEEP.name] = (model_mismatch.SWEEP, model_mismatch.analyse)
    named[dm_scaling.SWEEP.name] = (dm_scaling.SWEEP, dm_scaling.analyse)
    return named


def _sweep(args) -> int:
    from .runs import sweep as sweeps

    if args.list or not args.name:
        if not args.list:
            raise ConfigError("name a sweep (wavefront-rl sweep --list shows them)")
        for s, _ in _named_sweeps().values():
            print(sweeps.describe(s) + "\n")
        return 0
    named = _named_sweeps()
    if args.name not in named:
        raise ConfigError(f"unknown sweep {args.name!r}; sweeps: {', '.join(named)}")
    sweep, analyse = named[args.name]
    if args.address is not None and args.executor != "ray":
        raise ConfigError(f"--address {args.address} is for the ray executor; add --executor ray")
    for name, v in (("--total-steps", args.total_steps), ("--stop-at-steps", args.stop_at_steps)):
        if v is not None and v < 1:
            raise ConfigError(f"{name} must be an integer >= 1, got {v}")
    output = args.output or Path("runs/quick" if args.quick else "results")
    if args.dry_run:
        from .runs.early_stop import read_decision

        planned, programs = sweeps.plan(sweep, output, args.seeds, args.total_steps, args.quick,
                                        early_stop=not args.no_early_stop, all_runs=args.all_runs)
        for p in planned:
            d = read_decision(p.run_dir) if p.status == "decided" else None
            extra = f"  {d['verdict']} (SR {d['strehl_avg']:.4f})" if d else ""
            print(f"{p.run.name:28s} {p.status:9s} update {p.update:5d}/{p.cfg.algo.num_updates}  "
                  f"{p.run_dir}{extra}")
        print(f"{len(programs)} program(s) to train")
        return 0
    planned = sweeps.run_sweep(sweep, output, args.seeds, args.total_steps, args.quick,
                               args.executor, args.address, progress=not args.no_progress,
                               analyse=None if args.no_analyses else analyse,
                               stop_at_steps=args.stop_at_steps,
                               early_stop=not args.no_early_stop, all_runs=args.all_runs)
    for p in planned:
        print(f"{p.run.name:28s} {p.status:9s} {p.run_dir}")
    return 0


def _report(args) -> int:
    from .reproduction.report import build_report

    if not args.results_dir.is_dir():
        raise ConfigError(f"results folder {args.results_dir} does not exist" if not args.results_dir.exists()
                          else f"results folder {args.results_dir} is not a directory")
    out = build_report(args.results_dir, args.output, args.figures)
    print(f"wrote {out}")
    return 0


def _train(args) -> int:
    from .runs import rundir, trainer
    from .runs.memory import check_run_memory

    if args.stop_at_steps is not None and args.stop_at_steps < 1:
        raise ConfigError(f"--stop-at-steps must be an integer >= 1, got {args.stop_at_steps}")
    if args.checkpoint_every is not None and args.checkpoint_every < 1:
        raise ConfigError(f"--checkpoint-every must be an integer >= 1, got {args.checkpoint_every}")
    if args.bench is not None:
        return _train_bench(args)
    bench_only = [name for name, v in (("--init-from", args.init_from),
                                       ("--init-seed-index", args.init_seed_index),
                                       ("--checkpoint-frames", args.checkpoint_frames),
                                       ("--timeout-s", args.timeout_s)) if v is not None]
    if bench_only:
        raise ConfigError(f"{', '.join(bench_only)}: only for a training through a bench "
                          "(give --bench ADDRESS)")
    if args.resume is not None:
        given = [name for name, v in (("--set", args.overrides), ("--total-steps", args.total_steps),
                                      ("--seed", args.seed), ("--seeds", args.seeds),
                                      ("--agent", args.agent),
                                      ("--config", args.config), ("--output", args.output))
                 if v not in (None, [])]
        if given:
            raise ConfigError(f"--resume continues a run as configured; it takes no {', '.join(given)}")
        cfg = rundir.load_run_config(args.resume)
        summary = trainer.train_run(cfg, args.resume, resume=True, checkpoint_every=args.checkpoint_every,
                                progress=not args.no_progress, tensorboard=args.tensorboard or None,
                                stop_at_timesteps=args.stop_at_steps)
        out = args.resume
    else:
        seeds = [args.seed] if args.seed is not None else args.seeds
        config = args.config or "reference"
        cfg = resolve(read_config_file(config), args.overrides, seeds, args.total_steps, args.agent)
        name = Path(config).stem if config.endswith(".toml") else config
        if not cfg.agent.predates_agents:  # a run of another agent than the paper's
            name = f"{name}-{cfg.agent.name}"
        out = args.output or Path("runs") / name
        check_run_memory(cfg)  # before the run directory exists
        rundir.prepare_run_dir(out, cfg)
        summary = trainer.train_run(cfg, out, checkpoint_every=args.checkpoint_every, progress=not args.no_progress,
                                tensorboard=args.tensorboard, stop_at_timesteps=args.stop_at_steps)
    across = summary["final_benchmark_strehl_across_seeds"]
    if across:
        print(f"{out}: {summary['timesteps']:,} steps, benchmark SR mean {across['mean']:.4f} "
              f"(p25 {across['p25']:.4f}, p75 {across['p75']:.4f}) in {summary['wall_s']:.0f} s")
    return _interrupted_code() if summary["interrupted"] else 0


def _interrupted_code(stop=None) -> int:
    """130 after SIGINT, 143 after SIGTERM (128 + the signal's number), as a shell reports it:
    the first signal ``stop`` (a :class:`~wavefront_rl.runs.signals.Stop`; default: the one
    listening now) received; 130 when no listener saw one (a ``KeyboardInterrupt``)."""
    from .runs import signals

    stop = stop or signals.current()
    return 130 if stop is None else stop.exit_code


def _train_bench(args) -> int:
    from .bench.train import (CHECKPOINT_FRAMES, initial_params_from, require_gymnasium,
                              resume_on_bench, run_config_raw, train_on_bench)

    given = [name for name, v in (("--seeds", args.seeds), ("--stop-at-steps", args.stop_at_steps),
                                  ("--checkpoint-every", args.checkpoint_every),
                                  ("--tensorboard", args.tensorboard or None)) if v is not None]
    if given:
        hint = " (--checkpoint-frames sets its checkpoints)" if args.checkpoint_every is not None else ""
        raise ConfigError(f"--bench trains one seed frame by frame; it takes no {', '.join(given)}{hint}")
    if args.init_seed_index is not None and args.init_from is None:
        raise ConfigError("--init-seed-index picks a seed of --init-from RUN; give --init-from")
    if args.checkpoint_frames is not None and args.checkpoint_frames < 1:
        raise ConfigError(f"--checkpoint-frames must be an integer >= 1, got {args.checkpoint_frames}")
    if args.timeout_s is not None and not args.timeout_s > 0:
        raise ConfigError(f"--timeout-s must be a number > 0 (s), got {args.timeout_s}")
    timeout_s = 1.0 if args.timeout_s is None else args.timeout_s

    def on_update(frames, info):
        if not args.no_progress:
            print(f"{frames:,}/{total:,} frames: mean reward {info['reward_mean']:.4f}, SR "
                  f"estimate {info['strehl_measured_mean']:.4f}", file=sys.stderr, flush=True)

    try:
        if args.resume is not None:
            if args.init_from is not None:
                raise ConfigError("--resume continues a bench run from its own checkpoint; it takes "
                                  "no --init-from (a run starts from another's parameters only when "
                                  "it begins)")
            given = [name for name, v in (("--set", args.overrides), ("--total-steps", args.total_steps),
                                          ("--seed", args.seed), ("--agent", args.agent),
                                          ("--config", args.config), ("--output", args.output))
                     if v not in (None, [])]
            if given:
                raise ConfigError(f"--resume continues a run as configured; it takes no {', '.join(given)}")
            from .runs.rundir import load_run_config

            out = args.resume
            total = load_run_config(out).algo.total_timesteps
            r = resume_on_bench(out, args.bench, timeout_s, on_update,
                                checkpoint_frames=args.checkpoint_frames)
        else:
            seeds = None if args.seed is None else [args.seed]
            initial = None
            if args.init_from is not None:
                initial = initial_params_from(args.init_from, args.init_seed_index or 0)
            if args.config is None and initial is not None:
                raw, name = run_config_raw(args.init_from), Path(args.init_from).name
                seeds = seeds or [0]
            else:
                config = args.config or "reference"
                raw, name = read_config_file(config), Path(config).stem
            cfg = resolve(raw, args.overrides, seeds, args.total_steps, args.agent)
            require_gymnasium(cfg.agent)  # refuse an agent that cannot, before connecting
            out = args.output or Path("runs") / f"{name}-{cfg.agent.name}-bench"
            total = cfg.algo.total_timesteps
            r = train_on_bench(cfg, args.bench, out, timeout_s, on_update, initial=initial,
                               checkpoint_frames=args.checkpoint_frames or CHECKPOINT_FRAMES)
    except (TimeoutError, RuntimeError, ValueError) as e:
        raise ConfigError(str(e)) from None
    print(f"{out}: {r['frames']:,} frames through {args.bench} ({r['session_frames']:,} in "
          f"{r['wall_s']:.0f} s, {r['frames_per_s']:.1f} frames/s); frame log "
          f"{out / 'frames.h5'}: {r['log_frames']:,} frames")
    return 0


def _writable_file(path: Path) -> None:
    """Fail now, with one line, if ``path`` cannot be written (before any work is done)."""
    if path.is_dir():
        raise ConfigError(f"--output {path} is a directory; give a .json file path")
    existed = path.exists()
    try:
        with open(path, "a"):
            pass
    except OSError as e:
        raise ConfigError(f"cannot write --output {path}: {e.strerror or e}") from None
    if not existed:
        path.unlink()


def _snr_value(text: str, option: str = "--snr"):
    if text.strip().lower() == "none":
        return None
    try:
        v = float(text)
    except ValueError:
        raise ConfigError(f"{option} must be a number > 0 or 'none' (noise-free), got {text!r}") from None
    if not v > 0:
        raise ConfigError(f"{option} must be a number > 0 or 'none' (noise-free), got {text!r}")
    return v


def _env_changes(args, fields) -> dict:
    """The ``EnvParams`` changes given on the command line among ``fields`` (``--snr`` parsed)."""
    changes = {f: getattr(args, f) for f in fields if getattr(args, f) is not None}
    if "snr" in changes:
        changes["snr"] = _snr_value(changes["snr"])
    return changes


def _compare(args) -> int:
    from .estimators import PhaseDiversityConfig
    from .runs.compare import ESTIMATORS, compare

    names = [] if args.estimators.strip().lower() == "none" else \
        [e.strip() for e in args.estimators.split(",") if e.strip()]
    unknown = [e for e in names if e not in ESTIMATORS]
    if unknown:
        raise ConfigError(f"--estimators must be a comma-separated subset of {','.join(ESTIMATORS)} "
                          f"(or 'none'), got {', '.join(unknown)}")
    if args.screens is not None and args.screens < 1:
        raise ConfigError(f"--screens must be an integer >= 1, got {args.screens}")
    for opt, v in (("--supervised-samples", args.supervised_samples),
                   ("--supervised-cnn-samples", args.supervised_cnn_samples)):
        if v is not None and v < 1:
            raise ConfigError(f"{opt} must be an integer >= 1, got {v}")
    changes = _env_changes(args, ("rms_nm", "snr", "n_modes"))
    sweep = [_snr_value(s, "--snr-sweep") for s in args.snr_sweep.split(",")] if args.snr_sweep else []
    try:
        pd_config = PhaseDiversityConfig() if args.pd_starts is None else PhaseDiversityConfig(n_starts=args.pd_starts)
    except ValueError as e:
        raise ConfigError(f"--pd-starts: {e}") from None
    if args.output.exists() and not args.output.is_dir():
        raise ConfigError(f"--output {args.output} is a file; give a folder")
    compare(args.run_dirs, names, args.screens, args.seed, changes, args.output, sweep,
            args.supervised_samples, args.supervised_cnn_samples, pd_config, progress=not args.no_progress)
    print(f"wrote {args.output / 'comparison.md'}")
    return 0


def _evaluate(args) -> int:
    from .runs.policy import evaluate_policy, load_policies
    from .runs.rundir import load_run_config

    cfg = load_run_config(args.run_dir)
    if args.screens is not None and args.screens < 1:
        raise ConfigError(f"--screens must be an integer >= 1, got {args.screens}")
    changes = _env_changes(args, ("rms_nm", "snr", "episode_length"))
    try:
        p = cfg.env.replace(**changes)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    out = args.output or args.run_dir / "evaluation.json"
    _writable_file(out)
    results = []
    for policy in load_policies(args.run_dir):  # one read of the checkpoint for every seed
        r = evaluate_policy(policy, p, args.screens, args.seed)
        r["seed"] = policy.seed
        results.append(r)
        print(f"seed {policy.seed}: SR mean {r['strehl']['mean']:.4f} median {r['strehl']['median']:.4f} "
              f"(p25 {r['strehl']['p25']:.4f}, p75 {r['strehl']['p75']:.4f}) on {r['screens']}")
        print("  " + _wrapping_line(r["wrapping"]))
    out.write_text(json.dumps({"run": str(args.run_dir), "results": results}, indent=2, default=str))
    print(f"wrote {out}")
    return 0


def _bench(args) -> int:
    from .bench.server import BenchServer, serve_until_signal
    from .bench.simulated import SimulatedBench

    cfg = resolve(read_config_file(args.config or "reference"), args.overrides)
    try:
        bench = SimulatedBench(cfg.env, args.seed, frame_rate_hz=args.frame_rate_hz,
                               latency_s=args.latency_s)
        server = BenchServer(bench, args.address, args.watchdog_s, args.allow_faults)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    serve_until_signal(server)
    return 0


def _correct(args) -> int:
    from tqdm import tqdm

    from .bench.correct import correct
    from .runs.policy import load_policy

    policy = load_policy(args.run_dir, args.seed_index)
    bar = tqdm(total=args.frames, disable=args.no_progress, unit="frame", file=sys.stderr)

    def on_frame(i, info):
        if i == 0:
            bar.write(f"flat DM: SR estimate {info['strehl_measured']:.4f}")
            return
        bar.set_postfix_str(f"SR {info['strehl_measured']:.4f}")
        bar.update(1)

    try:
        r = correct(policy, args.bench, args.frames, args.log, args.timeout_s, slew_nm=args.slew_nm,
                    on_frame=on_frame)
    except (ValueError, TimeoutError, RuntimeError) as e:
        raise ConfigError(str(e)) from None
    finally:
        bar.close()
    print(f"{r['frames']} frames in {r['wall_s']:.2f} s ({r['frames_per_s']:.1f} frames/s): "
          f"SR estimate {r['strehl_flat']:.4f} flat -> {r['strehl_final']:.4f} "
          f"(best {r['strehl_best']:.4f}, mean of the last 10 {r['strehl_last10_mean']:.4f})"
          + (f"; frames logged to {args.log}" if args.log else ""))
    return 0


def _wrapping_line(w: dict) -> str:
    """The tail a mean hides, in one line: end states that are wrapped or reach half a wave."""
    sr = lambda v: "-" if v is None else f"{v:.4f}"
    return (f"wrapped end states {100 * w['wrapped_screens']:.1f} % (SR {sr(w['strehl_wrapped_mean'])}, "
            f"others {sr(w['strehl_unwrapped_mean'])}); reaching half a wave "
            f"{100 * w['half_wave_screens']:.1f} % (SR {sr(w['strehl_half_wave_mean'])})")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from .runs.programs import ProgramsFailed
    from .runs.rundir import TrainingDiverged
    from .runs.sweep import SweepInterrupted
    from .runs import signals
    from .runs.trainer import StoppedNow

    # A training obeys Ctrl-C and SIGTERM from here on, whatever it is doing (runs/signals.py);
    # a training through a bench has its own handling (bench/safety.py).
    trains = args.command == "sweep" or (args.command == "train" and args.bench is None)
    stop = None
    try:
        with signals.listening(exit_in_setup=True) if trains else contextlib.nullcontext() as stop:
            code = {"train": _train, "evaluate": _evaluate, "compare": _compare,
                    "sweep": _sweep, "report": _report, "bench": _bench,
                    "correct": _correct}[args.command](args)
            sys.stdout.flush()  # here, not at exit, so that a closed pipe is caught below
        return code
    except (ConfigError, TrainingDiverged, ProgramsFailed) as e:
        print(f"wavefront-rl: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # The reader went away (``wavefront-rl sweep --list | head``): stop quietly, as
        # other Unix tools do. Pointing stdout at /dev/null keeps Python's flush at exit from
        # raising a second BrokenPipeError (the recipe of the Python signal documentation).
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except StoppedNow:
        # Ctrl-C / SIGTERM twice: the training stopped at once, its last completed update saved,
        # while the update in flight still runs in XLA on a worker thread. Interpreter shutdown
        # would tear JAX down under that thread (an abort), so leave now, as the user asked.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_interrupted_code(stop))
    except (SweepInterrupted, KeyboardInterrupt):
        # A sweep whose training was interrupted (it said how to resume) or Ctrl-C outside a
        # training: the shell's convention for an interrupted command, so that `&&` does not
        # go on.
        return _interrupted_code(stop)


if __name__ == "__main__":
    sys.exit(main())
