"""Where an agent on the actuator mirror leaves its error: per mirror mode, per step.

Usage: python scripts/actuator_dm_modes.py RUN_DIR [RUN_DIR ...] [--bands 0 2 5 9 20 40 80 124]

For each trained run (``dm="gaussian"``), one benchmark episode per screen (the 100 benchmark
screens, their noise), then, after every step, the residual wavefront over the pupil split
into (a) its projection on the mirror's own frequency-ordered modes (what the mirror could still
correct: the agent's own error; the fitting limit leaves nothing there, its residual being
orthogonal to the mirror's surfaces) and (b) the rest (the fitting error, which no command
removes). Printed: the RMS of (a) and (b) after each step, and the RMS of (a) per band of
mirror modes (``--bands`` edges, lowest spatial frequency first) after the last step, with each
band's RMS in the screens before correction; all in nm, means of squares over screens.
"""

from __future__ import annotations

import argparse

import jax.numpy as jnp
import numpy as np

from wavefront_rl import load_policy
from wavefront_rl.env import core
from wavefront_rl.optics import dm as _dm
from wavefront_rl.runs.policy import run_policy_episode


def residual_maps(policy):
    """``(p, screens, residuals (steps + 1, n, n_pix))``: the residual over the pupil (nm,
    piston in) before correction and after every step of the benchmark episode."""
    p, screens, info0, infos = run_policy_episode(policy)
    pupil = p.mirror.model.pupil
    zero = jnp.zeros((screens.shape[0], p.n_actuators), jnp.float32)
    maps = [core.residual_nm(screens, zero, p)]
    for a in infos["action"]:
        maps.append(core.residual_nm(screens, a, p))
    return p, screens, np.stack([np.asarray(m, np.float64).reshape(m.shape[0], -1)[:, pupil]
                                 for m in maps])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--bands", type=int, nargs="+", default=[0, 2, 5, 9, 20, 40, 80, 124])
    args = ap.parse_args(argv)
    for run in args.runs:
        policy = load_policy(run)
        p, _, res = residual_maps(policy)
        # the nominal mirror's frequency-ordered modes, whatever basis the agent commands
        mirror = _dm.make_mirror(p.n_pupil, p.dm_actuators_across, float(p.dm_coupling),
                                 float(p.dm_stroke_nm))
        modes = mirror.modes[:, mirror.pupil]
        n = modes.shape[1]
        res = res - res.mean(axis=-1, keepdims=True)  # piston removed
        coef = res @ modes.T / n  # (steps + 1, screens, n_active) nm RMS per mode
        inside = np.sqrt(np.mean(np.sum(coef**2, axis=-1), axis=-1))
        total = np.sqrt(np.mean(np.mean(res**2, axis=-1), axis=-1))
        outside = np.sqrt(np.maximum(total**2 - inside**2, 0.0))
        print(f"\n## {run}: {p.n_actuators} commands, basis "
              f"{'actuators' if p.dm_n_controlled is None else p.dm_basis}")
        print("| after step | residual RMS | in the mirror's modes (the agent's error) | "
              "outside them (fitting error) |")
        print("| --- | --- | --- | --- |")
        for s in range(res.shape[0]):
            print(f"| {s} | {total[s]:.1f} | {inside[s]:.1f} | {outside[s]:.1f} |")
        edges = [b for b in args.bands if b <= mirror.n_active]
        print("\n| mirror modes | frequency, cycles/D | screens' RMS | agent's error after the last "
              "step | fraction left |")
        print("| --- | --- | --- | --- | --- |")
        for lo, hi in zip(edges[:-1], edges[1:]):
            before = np.sqrt(np.mean(np.sum(coef[0, :, lo:hi] ** 2, axis=-1)))
            after = np.sqrt(np.mean(np.sum(coef[-1, :, lo:hi] ** 2, axis=-1)))
            f = mirror.mode_frequency
            print(f"| {lo}-{hi - 1} | {f[lo]:.2f}-{f[hi - 1]:.2f} | {before:.1f} | {after:.1f} | "
                  f"{after / max(before, 1e-9):.2f} |")


if __name__ == "__main__":
    main()
