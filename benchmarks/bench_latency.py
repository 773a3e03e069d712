"""Round-trip latency and frames/s of a bench server over localhost, 16x16 against 64x64 images.

Usage: python benchmarks/bench_latency.py [--repeats 2000] [--port 5611]

For each image size, a server process (``wavefront_rl.bench.server.BenchServer`` on
``tcp://127.0.0.1:PORT``) serves one of two benches, and this process times ``step`` requests
(a command out, both images back):

* ``transport``: a bench that returns a stored frame at once: what ZeroMQ, the message schema
  and the server's checks cost, the floor of any bench;
* ``simulated``: :class:`~wavefront_rl.bench.simulated.SimulatedBench` (the exact simulator
  computing each noisy frame), unpaced.

and for each, two clients: ``BenchClient.step`` (the bare round trip) and ``BenchEnv.step``
(the whole client: safety layer, observation, Strehl estimate and reward). It prints the
median and 99th percentile of the latency (ms) and the frames per second (1 / mean).
"""

import argparse
import subprocess
import sys
import time

import numpy as np

SIZES = (16, 64)


class StoredFrameBench:
    """A bench that returns one stored frame at once (no physics, no camera)."""

    def __init__(self, pixels: int):
        from wavefront_rl.bench.simulated import SimulatedBench
        from wavefront_rl.env.params import EnvParams

        sim = SimulatedBench(EnvParams(detector_pixels=pixels))
        self._desc = {**sim.describe(), "name": "stored-frame"}
        self._frame = sim.grab()
        self._index = 0

    def apply(self, command_nm):
        pass

    def grab(self):
        import dataclasses

        self._index += 1
        return dataclasses.replace(self._frame, timestamp_s=time.time(), frame_index=self._index)

    def introduce_aberration(self, coeffs_nm):
        raise NotImplementedError("a stored frame has no aberration to change")

    def describe(self):
        return self._desc


def serve(kind: str, pixels: int, port: int) -> None:
    from wavefront_rl.bench.server import BenchServer, serve_until_signal
    from wavefront_rl.bench.simulated import SimulatedBench
    from wavefront_rl.env.params import EnvParams

    bench = StoredFrameBench(pixels) if kind == "transport" else SimulatedBench(EnvParams(detector_pixels=pixels))
    serve_until_signal(BenchServer(bench, f"tcp://127.0.0.1:{port}", watchdog_s=30.0, log=lambda s: None))


def _times(fn, repeats: int) -> np.ndarray:
    for _ in range(50):  # warm up
        fn()
    out = np.empty(repeats)
    for i in range(repeats):
        t = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t
    return out


def measure(kind: str, pixels: int, port: int, repeats: int) -> dict:
    from wavefront_rl.bench.client import BenchClient, BenchTimeout
    from wavefront_rl.bench.gym_env import BenchEnv

    proc = subprocess.Popen([sys.executable, __file__, "--serve", kind, str(pixels), str(port)])
    address = f"tcp://127.0.0.1:{port}"
    try:
        probe = BenchClient(address, timeout_s=0.5, tries=1)
        for _ in range(240):
            try:
                n = probe.describe()["n_actuators"]
                break
            except BenchTimeout:
                continue
        probe.close()
        client = BenchClient(address, timeout_s=5.0)
        cmd = np.zeros(n, np.float32)
        bare = _times(lambda: client.step(cmd), repeats)
        client.release()
        client.close()
        env = BenchEnv(address, episode_length=10**9, timeout_s=5.0)
        env.reset()
        action = np.zeros(n, np.float32)
        full = _times(lambda: env.step(action), repeats)
        env.close()
    finally:
        proc.terminate()
        proc.wait()
    return {"bare": bare, "env": full}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=2000)
    ap.add_argument("--port", type=int, default=5611)
    ap.add_argument("--serve", nargs=3, metavar=("KIND", "PIXELS", "PORT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.serve:
        return serve(args.serve[0], int(args.serve[1]), int(args.serve[2]))
    rows = []
    for kind in ("transport", "simulated"):
        for pixels in SIZES:
            r = measure(kind, pixels, args.port, args.repeats)
            for client, t in r.items():
                rows.append((kind, client, pixels, np.median(t) * 1e3, np.percentile(t, 99) * 1e3,
                             1.0 / t.mean()))
    print(f"{args.repeats} step requests each, localhost (median / p99 round trip, frames/s = 1/mean)")
    print(f"{'bench':10s} {'client':14s} " + "".join(f"{f'{m}x{m}':>28s}" for m in SIZES))
    for kind in ("transport", "simulated"):
        for client in ("bare", "env"):
            cells = [r for r in rows if r[0] == kind and r[1] == client]
            name = "BenchClient" if client == "bare" else "BenchEnv"
            print(f"{kind:10s} {name:14s} " + "".join(
                f"{f'{med:.3f} / {p99:.3f} ms, {fps:,.0f}/s':>28s}" for *_, med, p99, fps in cells))


if __name__ == "__main__":
    main()
