"""Pupil sampling convergence: worst max-absolute image difference against a 512-sample pupil.

Usage: python scripts/pupil_sampling.py [--draws 100] [--samples 24,32,40,48,64] [--psd-exponent A]

For each candidate sampling N_D, draws random screens as the environment does (21 modes, 125 nm),
computes both noise-free images (peak-normalised, "common" normalisation) and prints the median
and worst, over draws, of the max absolute difference from the same screens at 512 samples.
"""

import argparse

import jax
import numpy as np

jax.config.update("jax_enable_x64", False)

# (the imports below come after the x64 setting on purpose: ruff E402 is waived for them)
from wavefront_rl.env.params import EnvParams  # noqa: E402
from wavefront_rl.optics.aberrations import sample_aberrations  # noqa: E402
from wavefront_rl.optics.instrument import images_peak_units, make_instrument  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=100)
    ap.add_argument("--samples", default="24,28,32,40,48,64")
    ap.add_argument("--reference", type=int, default=512)
    ap.add_argument("--psd-exponent", type=float, default=EnvParams().psd_exponent)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    c = sample_aberrations(jax.random.PRNGKey(args.seed), (args.draws,), 21, 21, 125.0,
                           args.psd_exponent, 500.0)
    ref = np.asarray(images_peak_units(make_instrument(n_pupil=args.reference), c))
    print(f"{args.draws} draws, 21 modes, 125 nm, psd_exponent {args.psd_exponent}, "
          f"reference {args.reference} samples")
    print("N_D  median_maxabs  worst_maxabs")
    for n in map(int, args.samples.split(",")):
        img = np.asarray(images_peak_units(make_instrument(n_pupil=n), c))
        d = np.abs(img - ref).reshape(args.draws, -1).max(axis=1)
        print(f"{n:4d}  {np.median(d):.2e}      {d.max():.2e}")


if __name__ == "__main__":
    main()
