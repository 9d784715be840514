"""Where the time of fit(method=MAP()) goes at N arms (bench_scale's problem), stage by stage."""
import sys, time, warnings, resource, collections
import jax, numpy as np
import bayes_rmab as br
from bayes_rmab.inference import fitting, dfirl
N = int(sys.argv[1])
T = collections.defaultdict(float); C = collections.defaultdict(int)
def timed(module, name, block=True):
    f = getattr(module, name)
    def g(*a, **k):
        t0 = time.perf_counter(); c0 = time.process_time()
        out = f(*a, **k)
        if block: jax.block_until_ready(out)
        T[name] += time.perf_counter() - t0; T[name + " cpu"] += time.process_time() - c0; C[name] += 1
        return out
    setattr(module, name, g)
for name in ("expert_data", "site_shapes", "_check_memory", "run_map", "to_inference_data", "diagnose", "prior_for_mode"):
    timed(fitting, name, block=False)
for name in ("dfirl_init", "dfirl_run", "dfirl_latents"):
    timed(dfirl, name)
pk, rk, ok = jax.random.split(jax.random.key(0), 3)
problem = br.random_rmab(pk, N, 2, budget=max(1, N // 100), discount=0.99)
rewards = br.random_rewards(rk, N, 2)
traj = br.rollout(ok, problem, rewards, n_trajectories=3, horizon=10, temperature=0.1)
jax.block_until_ready(traj)
t0 = time.perf_counter(); c0 = time.process_time()
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    result = br.fit(br.RMABDataset(problem, traj), method=br.MAP(), progress_bar=False, seed=0)
total = time.perf_counter() - t0
print(f"N={N} fit total {total:.1f} s (cpu {time.process_time() - c0:.1f} s); updates {result.idata.fit_history.attrs['updates']}")
for k in sorted(T):
    if not k.endswith(" cpu"): print(f"  {k:20s} {T[k]:7.2f} s (cpu {T[k + ' cpu']:7.2f}) x{C[k]}")
print("peak MiB", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
