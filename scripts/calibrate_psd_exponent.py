"""Calibrate the aberration PSD exponent alpha on the paper's own numbers.

Usage: python scripts/calibrate_psd_exponent.py [--alphas 0,0.5,1,1.5,2] [--screens 2000]

For each alpha it prints
  (a) the median total RMS of 27-mode screens whose first 21 modes are at 125 nm
      (after the tip/tilt cap; paper, section 5.6: about 135 nm);
  (b) the median Strehl ratio left when the first 21 modes are removed from such screens
      (paper: 0.72), with the 25th-75th percentiles;
  (c) the median brightest-pixel SNR of the in-focus image before correction for the reference
      21-mode screens, at global SNR 100 and 10 (paper, section 5.5: about 43 and 4).
"""

import argparse

import jax
import numpy as np

from wavefront_rl.env.core import sample_screen
from wavefront_rl.env.params import EnvParams
from wavefront_rl.optics.instrument import images_peak_units, strehl_from_images
from wavefront_rl.optics.noise import peak_photons


def pixel_snr(counts, read_noise_e=1.0):
    return counts / np.sqrt(counts + read_noise_e**2)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--alphas", default="0,0.5,1,1.25,1.5,1.75,2,2.5")
    ap.add_argument("--screens", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    key = jax.random.PRNGKey(args.seed)
    print(f"{args.screens} screens per alpha; paper: (a) ~135 nm, (b) 0.72, (c) ~43 and ~4")
    print("alpha  (a)rms27_nm  (b)SR_limit[p25,p75]   (c)snr_pix@100  @10")
    for alpha in map(float, args.alphas.split(",")):
        p27 = EnvParams(n_modes=27, n_actuators=21, psd_exponent=alpha)
        c27 = sample_screen(key, p27, (args.screens,))
        rms27 = np.sqrt(np.sum(np.asarray(c27) ** 2, axis=-1))
        rest = c27.at[:, :21].set(0.0)
        sr_lim = np.asarray(strehl_from_images(images_peak_units(p27.instrument, rest)))
        p21 = EnvParams(psd_exponent=alpha)
        c21 = sample_screen(key, p21, (args.screens,))
        peak = np.asarray(strehl_from_images(images_peak_units(p21.instrument, c21)))
        snrs = [np.median(pixel_snr(peak * peak_photons(s, 1.0))) for s in (100.0, 10.0)]
        q = np.percentile(sr_lim, [25, 50, 75])
        print(f"{alpha:5.2f}  {np.median(rms27):8.1f}     {q[1]:.3f} [{q[0]:.3f}, {q[2]:.3f}]"
              f"     {snrs[0]:6.1f}       {snrs[1]:5.2f}")


if __name__ == "__main__":
    main()
