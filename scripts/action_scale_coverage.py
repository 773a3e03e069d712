"""How much of the sampled aberrations a DM action scale can correct.

Usage: python scripts/action_scale_coverage.py [--scales 68.86,62.5,51.65] [--screens 100000]
       [--psd-exponent 1.0]

For each scale (nm; per mode the DM reaches +-scale): the fraction of coefficients and of
screens beyond it, the RMS of what is left when every mode is corrected as far as the DM
reaches, and the mean Strehl ratio of that remainder (the ceiling of a perfect agent; exact
on-axis Strehl on the first 10,000 screens).
"""

import argparse

import jax
import numpy as np

from wavefront_rl.env.core import sample_screen
from wavefront_rl.env.params import EnvParams
from wavefront_rl.optics.instrument import strehl_exact


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scales", default=None, help="comma-separated nm (default: 1, 0.9, 0.75 x the default)")
    ap.add_argument("--screens", type=int, default=100_000)
    ap.add_argument("--psd-exponent", type=float, default=EnvParams().psd_exponent)
    args = ap.parse_args()
    p = EnvParams(psd_exponent=args.psd_exponent)
    default = p.resolved_action_scale_nm
    scales = ([float(s) for s in args.scales.split(",")] if args.scales
              else [default, 0.9 * default, 0.75 * default])
    c = np.asarray(sample_screen(jax.random.PRNGKey(0), p, (args.screens,)), np.float64)
    print(f"psd_exponent {p.psd_exponent}, {args.screens} screens, default scale {default:.2f} nm")
    print("scale nm   coeffs beyond   screens beyond   residual RMS nm (mean)   SR ceiling (mean)")
    for s in scales:
        excess = np.sign(c) * np.maximum(np.abs(c) - s, 0.0)
        rms = np.sqrt((excess**2).sum(axis=1))
        sr = np.asarray(strehl_exact(p.instrument, excess[:10_000].astype(np.float32)))
        print(f"{s:8.2f}   {np.mean(np.abs(c) > s):13.2e}   {np.mean((np.abs(c) > s).any(axis=1)):14.4f}"
              f"   {rms.mean():22.2f}   {sr.mean():17.4f}")


if __name__ == "__main__":
    main()
