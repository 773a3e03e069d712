"""The Cramer-Rao bound of the reference instrument against SNR and the residual it is evaluated at.

Usage: python scripts/crb_table.py [--snr 10,30,100,300,1000] [--residual-nm 0,7,30]

Prints a Markdown table of the minimum residual RMS (nm, controllable modes) of the next
estimate from two images, and the Strehl it allows (``wavefront_rl.estimators.crb``).
"""

import argparse

from wavefront_rl.env.params import EnvParams
from wavefront_rl.estimators.crb import cramer_rao_bound


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--snr", default="10,30,100,300,1000")
    ap.add_argument("--residual-nm", default="0,7,30")
    args = ap.parse_args()
    levels = [float(x) for x in args.residual_nm.split(",")]
    print("| SNR | " + " | ".join(f"bound at {r:g} nm residual: nm (SR)" for r in levels) + " |")
    print("|---|" + "---|" * len(levels))
    for snr in (float(s) for s in args.snr.split(",")):
        cells = []
        for r in levels:
            b = cramer_rao_bound(EnvParams(snr=snr), r)
            cells.append(f"{b['residual_nm']:.3f} ({b['strehl']:.4f})")
        print(f"| {snr:g} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
