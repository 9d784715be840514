"""Trace the default MAP (one jitted dfirl_step at a time) at N arms (bench_scale's problem): loss, max|g|, line-search steps, -g.u per update."""
import sys, time, json, warnings
import jax, jax.numpy as jnp, numpy as np, optax
import bayes_rmab as br
from bayes_rmab.inference import dfirl, fitting
N = int(sys.argv[1]); OUT = sys.argv[2]  # python map_trace.py 1000000 trace.json
pk, rk, ok = jax.random.split(jax.random.key(0), 3)
problem = br.random_rmab(pk, N, 2, budget=max(1, N // 100), discount=0.99)
rewards = br.random_rewards(rk, N, 2)
traj = br.rollout(ok, problem, rewards, n_trajectories=3, horizon=10, temperature=0.1)
captured = {}
def fake_run_map(spec, data, context, key, method, **kw):
    captured.update(spec=spec, data=data, context=context, key=key, method=method); raise KeyboardInterrupt
fitting.run_map = fake_run_map
try:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        br.fit(br.RMABDataset(problem, traj), method=br.MAP(), progress_bar=False, seed=0)
except KeyboardInterrupt:
    pass
spec, data, context, key, method = (captured[k] for k in ("spec", "data", "context", "key", "method"))
print("model", spec.name if hasattr(spec, "name") else spec, "method", method, flush=True)
state = dfirl.dfirl_init(data, context, model=spec.model, method=method, init_values=spec.start_values(data, context), key=key)
even = spec.even_sites(context)
@jax.jit
def step(state):
    _, loss_fn, _ = dfirl._objective(spec.model, data, context)
    g = jax.grad(loss_fn)(state.params)
    new, info = dfirl.dfirl_step(state, data, context, model=spec.model, method=method, even=even)
    dec = sum(jnp.sum(-gi * (new.params[k] - state.params[k])) for k, gi in g.items())
    try:
        ls = optax.tree_utils.tree_get(new.optimizer_state, "info").num_linesearch_steps
    except Exception:
        ls = jnp.int32(-1)
    return new, info, dec, ls
rows = []; t0 = time.perf_counter()
while int(state.stop) == 0:
    state, info, dec, ls = step(state)
    rows.append(dict(step=int(state.step), loss=float(info.loss), gmax=float(info.gradient_norm), dec=float(dec), ls=int(ls), t=time.perf_counter() - t0))
print("stop", br.STOP_REASONS[int(state.stop)], "updates", int(state.step), "loss %.3f" % rows[-1]["loss"], "ls total", sum(r["ls"] for r in rows), "t %.1f" % rows[-1]["t"])
json.dump(rows, open(OUT, "w"))
