"""Where VI's time and memory go with uncertain transitions (issue 22, item 3), in one process.

The fit of `benchmarks/bench_scale.py --stages vi --transitions joint` (M = 2, K = N/100, J = 3, H = 10,
float32, VI 100 steps and 20 draws), its stages timed (wall and CPU) by wrapping the functions `fit`
calls, and the resident memory sampled every 50 ms for each stage's peak; `vi_run` is compiled apart
(its XLA memory analysis printed) before its steps run.

    python docs/results/scale/vi_split.py 1000000
"""
import time, sys, threading, os, resource, warnings, functools
import jax, jax.numpy as jnp, numpy as np
import bayes_rmab as br
from bayes_rmab.inference import vi as V, fitting as F
n = int(sys.argv[1])
def rss():
    with open('/proc/self/status') as f:
        for l in f:
            if l.startswith('VmRSS'): return int(l.split()[1]) / 1024
stage = ["data"]; peaks = {}
def watch():
    while True:
        r = rss(); peaks[stage[0]] = max(peaks.get(stage[0], 0), r); time.sleep(0.05)
threading.Thread(target=watch, daemon=True).start()
t0 = time.perf_counter(); c0 = time.process_time()
pk, rk, ok = jax.random.split(jax.random.key(0), 3)
problem = br.random_rmab(pk, n, 2, budget=max(1, n // 100), discount=0.99)
rewards = br.random_rewards(rk, n, 2)
traj = br.rollout(ok, problem, rewards, n_trajectories=3, horizon=10, temperature=0.1)
dataset = br.RMABDataset(problem, traj, transition_concentration=20 * problem.transitions)
jax.block_until_ready(traj.states)
times = []
def mark(name):
    stage[0] = name
    times.append((name, time.perf_counter(), time.process_time()))
def timed(mod, name, label, block=True):
    orig = getattr(mod, name)
    @functools.wraps(orig)
    def wrapper(*a, **kw):
        prev = stage[0]; mark(label)
        out = orig(*a, **kw)
        if block: jax.block_until_ready(out)
        mark(prev + "+")
        return out
    setattr(mod, name, wrapper)
orig_run = V.vi_run
def spy_run(state, data, context, callback=None, **kw):
    mark("vi_run compile")
    c = orig_run.lower(state, data, context, callback, **kw).compile(); m = c.memory_analysis()
    print(f"vi_run args {m.argument_size_in_bytes/2**20:.0f} MiB out {m.output_size_in_bytes/2**20:.0f} temp {m.temp_size_in_bytes/2**20:.0f} MiB ({m.temp_size_in_bytes/n:.0f} B/arm)", flush=True)
    mark("vi_run steps")
    out = jax.block_until_ready(c(state, data, context, callback))
    mark("after steps")
    return out
V.vi_run = spy_run
timed(V, "vi_init", "vi_init")
timed(V, "_host_samples", "draws (vi_samples)")
timed(F, "to_inference_data", "to_inference_data")
timed(F, "diagnose", "diagnose")
timed(F, "site_shapes", "site_shapes")
timed(F, "_check_memory", "check_memory")
timed(F, "expert_data", "expert_data")
mark("fit start")
with warnings.catch_warnings():
    warnings.simplefilter("ignore", br.FitWarning)
    result = br.fit(dataset, method=br.VI(num_steps=int(os.environ.get("STEPS", 100)), num_samples=20), progress_bar=False, seed=0, transition_mode="joint")
mark("end")
print(f"fit wall {times[-1][1]-times[0][1]:.1f} s, cpu {times[-1][2]-times[0][2]:.1f} s, load {os.getloadavg()}")
for (a, t, c), (b, t2, c2) in zip(times, times[1:]):
    print(f"  {a:22s} {t2-t:7.2f} s wall {c2-c:7.2f} s cpu   peak {peaks.get(a,0):6.0f} MiB")
print("maxrss", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss/1024, "MiB")
print({g: {v: (result.idata[g][v].shape, str(result.idata[g][v].dtype)) for v in result.idata[g].data_vars} for g in result.idata.groups()})
print(result.idata.posterior.attrs["bayes_rmab_storage"])
