"""The numbers behind docs/actuator_dm.md: the actuator mirror against HCIPy, its active set, its
pupil sampling, its stroke, and the fitting limits of Zernike and stationary screens.

Usage: python scripts/actuator_dm_checks.py [--screens 100]

Prints markdown tables (a few minutes on 2 cores; everything is seeded).
"""

import argparse

import hcipy
import jax
import numpy as np

from wavefront_rl.env import core
from wavefront_rl.env.benchmark import benchmark_screens
from wavefront_rl.env.params import EnvParams
from wavefront_rl.optics import dm
from wavefront_rl.optics.aberrations import power_law_variance, stationary_screens
from wavefront_rl.optics.instrument import circular_aperture, pupil_polar
from wavefront_rl.optics.zernike import radial_orders, zernike_basis

WAVELENGTH = 500.0


def zernike_maps(n_pupil, n_modes):
    xx, yy = pupil_polar(n_pupil)
    return zernike_basis(n_modes, xx, yy).reshape(n_modes, -1)


def hcipy_agreement():
    print("## HCIPy agreement (max |ours - HCIPy| / RMS of HCIPy's)\n")
    print("| N | n_pupil | influence functions | surfaces of 20 random commands (float32, JAX) |")
    print("| --- | --- | --- | --- |")
    rng = np.random.default_rng(0)
    for n, n_pupil in ((8, 36), (12, 36), (24, 64)):
        grid = hcipy.make_pupil_grid(n_pupil, 1.0)
        ifs = hcipy.make_gaussian_influence_functions(grid, n, 1.0 / n, crosstalk=0.15)
        ref = np.asarray(ifs.transformation_matrix.todense()).T
        ours = dm.gaussian_influence(n_pupil, n)
        e_if = np.abs(ours - ref).max() / np.sqrt(np.mean(ref**2))
        mirror = dm.make_mirror(n_pupil, n)
        hdm = hcipy.DeformableMirror(ifs)
        worst = 0.0
        for _ in range(20):
            command = rng.uniform(-500, 500, mirror.n_active)
            full = np.zeros(n * n)
            full[mirror.active] = command
            hdm.actuators = full * 1e-9 / 2
            opd = np.asarray(hdm.opd) * 1e9
            got = np.asarray(dm.mirror_wavefront_nm(mirror, command), np.float64).ravel()
            worst = max(worst, np.abs(got - opd).max() / np.sqrt(np.mean(opd**2)))
        print(f"| {n} | {n_pupil} | {e_if:.1e} | {worst:.1e} |")
    print()


def unbounded_fit(influence, pupil, maps):
    """Least-squares residual RMS (nm) and commands of wavefront maps ``(k, n_pix)`` with the
    influence functions ``(n_act, n_pix)`` over the pupil samples ``pupil``, no stroke."""
    f = influence[:, pupil]
    f = f - f.mean(axis=1, keepdims=True)
    w = maps[:, pupil] - maps[:, pupil].mean(axis=1, keepdims=True)
    x = -np.linalg.solve(f @ f.T, f @ w.T).T
    res = w + x @ f
    return np.sqrt(np.mean(res**2, axis=1)), x, res


def zernike_screens(n_modes, alpha, n, n_pupil=36, rms=125.0, seed=0):
    """The paper's sampler (independent uniform coefficients), rescaled to ``rms`` over the pupil."""
    std = np.sqrt(power_law_variance(radial_orders(n_modes), alpha))
    c = np.random.default_rng(seed).uniform(-1, 1, (n, n_modes)) * std
    maps = c @ zernike_maps(n_pupil, n_modes)
    pupil = circular_aperture(n_pupil).ravel() > 0
    inside = maps[:, pupil] - maps[:, pupil].mean(axis=1, keepdims=True)
    return maps * (rms / np.sqrt(np.mean(inside**2, axis=1)))[:, None]


def active_sets(n_screens):
    print(f"## Which actuators are active: fitting error of {n_screens} 21-mode screens (125 nm, "
          "alpha = 1; least squares without a stroke)\n")
    print("| N | active set | actuators | residual RMS, nm | SR | p99 of max abs(command), nm |")
    print("| --- | --- | --- | --- | --- | --- |")
    p = EnvParams()
    c = np.asarray(core.sample_screen(jax.random.PRNGKey(0), p, (n_screens,)), np.float64)
    maps = c @ zernike_maps(36, 21)
    for n in (8, 12):
        full = dm.gaussian_influence(36, n)
        r = np.hypot(*dm.actuator_positions(n).T) * n  # in pitches
        for label, reach in (("centre in the pupil", n / 2), ("within half a pitch (default)",
                                                              n / 2 + 0.5), ("all N^2", 1e9)):
            active = r <= reach + 1e-9
            rms, x, res = unbounded_fit(full[active], circular_aperture(36).ravel() > 0, maps)
            sr = np.abs(np.mean(np.exp(2j * np.pi * res / WAVELENGTH), axis=1)) ** 2
            print(f"| {n} | {label} | {active.sum()} | {rms.mean():.1f} | {sr.mean():.3f} "
                  f"| {np.percentile(np.abs(x).max(axis=1), 99):.0f} |")
    print()


def sampling(n_screens):
    print("## Pupil samples per actuator pitch: fitting-limit residual RMS of 21-mode screens "
          "against 16 samples per pitch (largest relative difference over the screens)\n")
    p = EnvParams()
    c = np.asarray(core.sample_screen(jax.random.PRNGKey(0), p, (min(n_screens, 20),)), np.float64)
    print("| samples per pitch | N = 8 | N = 12 |")
    print("| --- | --- | --- |")
    rows = {}
    for n in (8, 12):
        def fit(n_pupil):
            influence = dm.gaussian_influence(n_pupil, n)[dm.active_actuators(n)]
            pupil = circular_aperture(n_pupil).ravel() > 0
            return unbounded_fit(influence, pupil, c @ zernike_maps(n_pupil, 21))[0]
        ref = fit(16 * n)
        for s in (1.5, 2.0, 2.5, 3.0, 4.0):
            rows.setdefault(s, []).append(np.abs(fit(int(round(s * n))) / ref - 1).max())
    for s, (a, b) in rows.items():
        print(f"| {s:g} | {a:.3f} | {b:.3f} |")
    print()


def fitting_limits(n_screens):
    print(f"## Fitting limits ({n_screens} screens each, 125 nm RMS over the pupil, stroke "
          f"{dm.DEFAULT_STROKE_NM:g} nm, 36-sample pupil)\n")
    print("| screens | edge / centre RMS | N = 8: residual nm, SR, saturated | N = 12: residual nm, "
          "SR, saturated |")
    print("| --- | --- | --- | --- |")
    pupil = circular_aperture(36) > 0
    xx, yy = pupil_polar(36)
    r = np.hypot(xx, yy)
    cases = {
        "Zernike, 21 modes, alpha = 1 (the paper's)": zernike_screens(21, 1.0, n_screens),
        "Zernike, 189 modes, alpha = 2": zernike_screens(189, 2.0, n_screens),
        "Zernike, 189 modes, alpha = 3": zernike_screens(189, 3.0, n_screens),
        "stationary, alpha = 2": np.asarray(stationary_screens(jax.random.PRNGKey(0), (n_screens,),
                                                               36, 125.0, 2.0), np.float64),
        "stationary, alpha = 3": np.asarray(stationary_screens(jax.random.PRNGKey(1), (n_screens,),
                                                               36, 125.0, 3.0), np.float64),
    }
    mirrors = {n: dm.make_mirror(36, n) for n in (8, 12)}
    for name, maps in cases.items():
        maps = maps.reshape(n_screens, 36, 36)
        var = np.mean(maps**2, axis=0)
        edge = np.sqrt(var[(r > 0.9) & pupil].mean() / var[r < 0.3].mean())
        cells = []
        for n, mirror in mirrors.items():
            fits = [dm.fitting_limit(mirror, w, WAVELENGTH) for w in maps]
            cells.append(f"{np.mean([f['rms_nm'] for f in fits]):.1f}, "
                         f"{np.mean([f['strehl'] for f in fits]):.3f}, "
                         f"{np.mean([f['saturated'] > 0 for f in fits]):.0%}")
        print(f"| {name} | {edge:.2f} | {cells[0]} | {cells[1]} |")
    print()
    print("## The environment's benchmark screens (100, seed 2024): fitting-limit SR\n")
    print("| env | mean SR | median | worst | mean residual nm |")
    print("| --- | --- | --- | --- | --- |")
    for n, n_modes in ((8, 21), (12, 21), (8, 105), (12, 105)):
        p = EnvParams(dm="gaussian", dm_actuators_across=n, n_modes=n_modes, detector_pixels=32)
        fits = [core.fitting_limit(s, p) for s in np.asarray(benchmark_screens(p))]
        sr = np.array([f["strehl"] for f in fits])
        print(f"| {n}x{n}, n_modes={n_modes} | {sr.mean():.4f} | {np.median(sr):.4f} | "
              f"{sr.min():.4f} | {np.mean([f['rms_nm'] for f in fits]):.1f} |")
    print()


def modes():
    print("## Mirror modes: RMS spatial frequency (cycles per D)\n")
    print("| N | active | first 6 | last | largest command of 1 nm RMS, first / last mode, nm |")
    print("| --- | --- | --- | --- | --- |")
    for n, n_pupil in ((8, 36), (12, 36), (24, 60)):
        m = dm.make_mirror(n_pupil, n)
        print(f"| {n} | {m.n_active} | {', '.join(f'{f:.2f}' for f in m.mode_frequency[:6])} | "
              f"{m.mode_frequency[-1]:.2f} | {np.abs(m.mode_to_command[:, 0]).max():.2f} / "
              f"{np.abs(m.mode_to_command[:, -1]).max():.1f} |")
    print()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--screens", type=int, default=100)
    args = ap.parse_args()
    hcipy_agreement()
    modes()
    active_sets(args.screens)
    sampling(args.screens)
    fitting_limits(args.screens)


if __name__ == "__main__":
    main()
