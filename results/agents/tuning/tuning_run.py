import sys, time, json
import jax, numpy as np
from wavefront_rl.agents import offpolicy as op
from wavefront_rl.env.benchmark import benchmark_evaluator
from wavefront_rl.env.params import EnvParams
kw = dict(a.split("=") for a in sys.argv[1:])
steps = int(float(kw.pop("steps", 300000)))
seeds = [int(s) for s in kw.pop("seeds", "0").split(",")]
import dataclasses, typing
fields = {f.name: f for f in dataclasses.fields(op.OffPolicyConfig)}
conv = {}
for k, v in kw.items():
    d = getattr(op.OffPolicyConfig, k)
    if isinstance(d, bool):
        conv[k] = v == "True"
    elif d is None:  # optional numbers (exploration_std_min, target_entropy)
        conv[k] = None if v == "None" else float(v)
    else:
        conv[k] = type(d)(v) if not isinstance(d, tuple) else tuple(int(x) for x in v.split(","))
cfg = op.OffPolicyConfig(total_timesteps=steps, **conv)
env = EnvParams()
env = env.replace(action_scale_nm=env.resolved_action_scale_nm)
ev = benchmark_evaluator(op.policy_function(cfg), env.canonical())
st = op.init(seeds, env, cfg, evaluate=ev)
t0 = time.time()
def cb(s, m):
    print(f"{int(m['timesteps'][0]):8d} {time.time()-t0:7.1f}s SR {np.round(m['bench_strehl_mean'],4)} train {m['train_strehl_mean'].mean():.3f} "
          f"closs {m['critic_loss'].mean():.2e} fresh {m['critic_error_fresh'].mean():.3f} q {m['q_mean'].mean():.3f} std {m['exploration_std'].mean():.4f} alpha {m['temperature'].mean():.2e}", flush=True)
op.train(st, callback=cb)
