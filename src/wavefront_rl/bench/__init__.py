"""A testbed in the loop: a bench protocol, a ZeroMQ server and client, a safety layer, frame logs.

Modules (``docs/testbed.md`` has the whole story):

* :mod:`~wavefront_rl.bench.protocol`: the :class:`Bench` protocol a hardware driver implements,
  its :class:`Frame` and description;
* :mod:`~wavefront_rl.bench.simulated`: :class:`SimulatedBench`, the exact simulator as a bench;
* :mod:`~wavefront_rl.bench.messages`: the wire format (JSON header + raw array frames);
* :mod:`~wavefront_rl.bench.server`: any bench served over ZeroMQ, one controlling client, a
  watchdog that flattens the DM;
* :mod:`~wavefront_rl.bench.client`: requests with timeouts, retries and reconnection (and
  :class:`LocalClient`, the same requests to a bench in this process);
* :mod:`~wavefront_rl.bench.safety`: stroke and slew limits, NaN guards, saturated and dropped
  frames, the flat DM on exit;
* :mod:`~wavefront_rl.bench.layout`: the simulator's observation, action and reward on frames;
* :mod:`~wavefront_rl.bench.gym_env`: ``gym.make("wavefront_rl/Bench-v0", address=...)``;
* :mod:`~wavefront_rl.bench.framelog`: HDF5 frame logs and their transitions;
* :mod:`~wavefront_rl.bench.correct`: the closed loop with a trained policy;
* :mod:`~wavefront_rl.bench.train`: training, fine-tuning and resuming through a bench, into
  a run directory (metrics, checkpoints, the frame log).

This layer sits beside :mod:`wavefront_rl.runs` (it may import ``optics``, ``env``, ``agents``
and ``runs``; nothing below imports it). Importing this package imports nothing (no ZeroMQ).
"""
