"""Draw what an episode that ends *wrapped* looks like, beside one that does not (docs/training.md).

Usage: python scripts/wrapped_example.py [RUN_DIR] [--screens 1000] [--output docs/figures/wrapped_end_state.png]

Runs the first seed of a trained run (default ``results/n_modes_36_length_10``, the 36-mode
agent with 10 steps) for one episode on fresh screens (``run_policy_episode``, as ``evaluate_policy``),
then picks two end states: the wrapped one
(:func:`wavefront_rl.env.benchmark.classify_wrapping`: images of a nearly corrected wavefront,
whole waves hiding the rest) whose Strehl ratio is the median of the wrapped ones, and the
unwrapped one at the median of the others. For each it draws the residual phase, the same
modulo 2 pi (what the images see), and the two noise-free images the agent would get next.

It also prints the mean Strehl ratio of the wrapped end states computed with finer pupil
samplings (``--samplings``, default 36, 72, 144 across): a wrapped rim can change by more than
pi between pixels, and this says whether its Strehl ratio is the pupil's sampling or physics.
"""

import argparse
from pathlib import Path

import numpy as np

from wavefront_rl.env import core
from wavefront_rl.env.benchmark import classify_wrapping
from wavefront_rl.reproduction.plots import _plt, _save
from wavefront_rl.runs.policy import load_policies, run_policy_episode
from wavefront_rl.optics.instrument import (images_peak_units, make_instrument, phase_wrapping, pupil_phase,
                                            strehl_exact, wrap_phase)


def end_states(policy, n_screens: int, seed: int = 0):
    """``(residual_nm (n, n_modes), strehl (n,), wrapping dict)`` at the end of one episode."""
    p, screens, _, infos = run_policy_episode(policy, n_screens=n_screens, seed=seed)
    residual = core.residual_nm(screens, infos["action"][-1], p)
    wrap = {k: np.asarray(v) for k, v in phase_wrapping(p.instrument, residual).items()}
    return np.asarray(residual), np.asarray(infos["strehl"][-1]), wrap


def _at_median(idx, strehl):
    return idx[np.argsort(strehl[idx])[len(idx) // 2]]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_dir", nargs="?", type=Path, default=Path("results/n_modes_36_length_10"))
    ap.add_argument("--screens", type=int, default=1000)
    ap.add_argument("--output", type=Path, default=Path("docs/figures/wrapped_end_state.png"))
    ap.add_argument("--samplings", default="36,72,144", help="pupil samples across for the sampling check")
    args = ap.parse_args(argv)
    if args.screens < 2:
        ap.error(f"--screens must be an integer >= 2, got {args.screens}")
    policy = load_policies(args.run_dir)[0]
    p = policy.env_params
    residual, strehl, wrap = end_states(policy, args.screens)
    is_wrapped = np.asarray(classify_wrapping(wrap, p.wavelength_nm)[0])
    wrapped, others = np.flatnonzero(is_wrapped), np.flatnonzero(~is_wrapped)
    if len(wrapped) == 0 or len(others) == 0:
        raise SystemExit(f"{args.run_dir}: {len(wrapped)} wrapped and {len(others)} unwrapped end states "
                         f"on {args.screens} screens; need one of each")
    picks = [("ends wrapped", _at_median(wrapped, strehl)), ("ends unwrapped", _at_median(others, strehl))]
    print(f"{args.run_dir} seed {policy.seed}: {len(wrapped)} of {args.screens} screens end wrapped "
          f"(mean SR {strehl[wrapped].mean():.4f}; the others {strehl[others].mean():.4f})")
    for n in (int(x) for x in args.samplings.split(",")):
        inst_n = make_instrument(n_pupil=n, n_modes=p.n_modes, wavelength_nm=p.wavelength_nm)
        sr_n = np.asarray(strehl_exact(inst_n, residual))
        print(f"  pupil sampled {n} across: mean SR of the wrapped end states {sr_n[wrapped].mean():.4f}, "
              f"of the others {sr_n[others].mean():.4f}")

    inst = p.instrument
    aperture = inst.aperture > 0.5
    plt = _plt()
    fig, axes = plt.subplots(2, 4, figsize=(9.2, 4.8), dpi=120)
    for row, (name, i) in zip(axes, picks):
        phase, modulo = (np.asarray(x) for x in wrap_phase(pupil_phase(inst, residual[i]), inst.aperture))
        images = np.asarray(images_peak_units(inst, residual[i]))
        vmax = max(np.pi, float(np.abs(phase[aperture]).max()))
        vmax_modulo = float(np.abs(modulo[aperture]).max()) or np.pi
        for ax, img, title, kw in (
                (row[0], np.where(aperture, phase, np.nan), "residual phase (rad)",
                 dict(cmap="RdBu_r", vmin=-vmax, vmax=vmax)),
                (row[1], np.where(aperture, modulo, np.nan), "the same modulo 2 pi (rad)",
                 dict(cmap="RdBu_r", vmin=-vmax_modulo, vmax=vmax_modulo)),
                (row[2], images[0], "in focus (next image)", dict(cmap="inferno", vmin=0, vmax=1)),
                (row[3], images[1], "diversity (next image)", dict(cmap="inferno", vmin=0))):
            im = ax.imshow(img, **kw)
            ax.set_xticks([]), ax.set_yticks([])
            ax.set_title(title, fontsize=8)
            bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
            bar.ax.tick_params(labelsize=7)
        row[0].set_ylabel(f"{name}\nSR {strehl[i]:.3f}\nRMS {wrap['rms_nm'][i]:.0f} nm, "
                          f"modulo one wave {wrap['wrapped_rms_nm'][i]:.0f} nm\n"
                          f"{100 * wrap['wrapped_fraction'][i]:.1f} % of the pupil beyond half a wave",
                          fontsize=8)
    fig.suptitle(f"End of a {p.episode_length}-step episode, {p.n_modes} modes ({args.run_dir.name}, seed "
                 f"{policy.seed}): images in units of the unaberrated in-focus peak", fontsize=9)
    print(f"wrote {_save(fig, args.output)}")


if __name__ == "__main__":
    main()
