"""Cost of NAF's networks on large detectors: the ``"mlp"`` and ``"cnn"`` encoders side by side.

Usage: python benchmarks/encoder_speed.py [--pixels 16 24 32 64] [--steps 20] [--rounds 3]

For each detector size M (two M x M images, plus the previous command of ``--commands``
entries) and each encoder of :class:`wavefront_rl.agents.offpolicy.OffPolicyConfig`, one
jit-compiled ``lax.scan`` of ``--steps`` NAF gradient steps (the one regression loss through
the two value networks, the precision and the actor, then Adam; minibatch 256, default
networks: what one iteration of training runs ``gradient_steps / policy_delay`` times) on a
fixed random minibatch. The configurations are timed in turn, ``--rounds`` times, so that other
load slows them alike; printed: median milliseconds per gradient step, the parameter count, and
the first layer's share of the multiply-adds.

Why it matters: the MLP's first layer has ``2 M^2 x 256`` weights per network, three networks
(two value networks and the actor); at 64 px it is 8 M multiply-adds per sample against 65 k
for the second layer, so the detector sets the learner's cost. The CNN encoder (two 3x3
convolutions of 16 and 32 channels, the second of stride 2, as patch matrix products) replaces
it by ``(M/2)^2 x 32`` features, which is no smaller.
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import optax

from wavefront_rl.agents import offpolicy


def gradient_scan(pixels: int, commands: int, encoder: str, steps: int, batch: int = 256):
    """``(run, n_params)``: ``run()`` does ``steps`` NAF gradient steps and blocks."""
    cfg = offpolicy.OffPolicyConfig(algorithm="naf", encoder=encoder)
    obs_size = 2 * pixels * pixels + commands
    params = offpolicy.init_params(jax.random.PRNGKey(0), obs_size, commands, cfg)
    net = {"critic": params["critic"], "actor": params["actor"]}
    tx = optax.adam(3e-4)
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(1), 3)
    x = jax.random.normal(k1, (batch, obs_size))
    a = jax.random.uniform(k2, (batch, commands), minval=-1, maxval=1)
    r = jax.random.normal(k3, (batch,))

    def loss(p):
        return offpolicy.critic_loss(p["critic"], x, a, r, cfg, p["actor"], x[:, -commands:])[0]

    def step(carry, _):
        p, opt = carry
        g = jax.grad(loss)(p)
        u, opt = tx.update(g, opt, p)
        return (optax.apply_updates(p, u), opt), None

    scan = jax.jit(lambda p, o: jax.lax.scan(step, (p, o), None, length=steps)[0])
    opt0 = tx.init(net)
    jax.block_until_ready(scan(net, opt0))  # compile
    n_params = sum(v.size for v in jax.tree.leaves(net))
    return (lambda: jax.block_until_ready(scan(net, opt0))), n_params


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pixels", type=int, nargs="+", default=[16, 24, 32, 64])
    ap.add_argument("--commands", type=int, default=124)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args(argv)
    print(f"jax {jax.__version__}, backend {jax.default_backend()}, {len(jax.devices())} device(s); "
          f"NAF gradient steps of minibatch 256, {args.commands} commands, default networks")
    cases = {}
    for m in args.pixels:
        for enc in offpolicy.ENCODERS:
            t0 = time.perf_counter()
            run, n = gradient_scan(m, args.commands, enc, args.steps)
            cases[(m, enc)] = (run, n, time.perf_counter() - t0)
    times = {k: [] for k in cases}
    for _ in range(args.rounds):
        for k, (run, _, _) in cases.items():
            t0 = time.perf_counter()
            run()
            times[k].append((time.perf_counter() - t0) / args.steps)
    print(f"{'detector':>9} {'encoder':>8} {'ms/grad step':>13} {'vs mlp':>7} {'params':>10} "
          f"{'compile s':>10}")
    for (m, enc), (_, n, compile_s) in cases.items():
        ms = 1e3 * statistics.median(times[(m, enc)])
        base = 1e3 * statistics.median(times[(m, "mlp")])
        print(f"{m:>6} px {enc:>8} {ms:>13.2f} {ms / base:>7.2f} {n:>10,} {compile_s:>10.1f}")


if __name__ == "__main__":
    main()
