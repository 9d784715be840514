"""`bayes-rmab report`'s stages timed one by one in one process (wall and CPU), with the peak RSS.

python run7_report_stages.py FOLDER ppc plan review write   (FOLDER: data.nc, posterior.nc; PYTHONPATH selects
the code; TRIM=1 hands freed heap back after each stage (glibc's malloc_trim); TAG names what is saved
to compare two codes: OUT/ppc_simulated_TAG.npy (the check's simulations), OUT/plan_TAG.csv,
OUT/questions_TAG.csv and OUT/report_TAG.html and .csv, OUT being $OUT or FOLDER/../prof).
run6's script with these files saved; the draws are read once, as `write_outputs` does since run7
(ONCE=0: once a stage, as before run7).  The command itself is timed by benchmarks/bench_cli_scale.py."""
import os, sys, time, threading, resource
folder = sys.argv[1]
what = sys.argv[2:] or ["ppc", "plan", "review", "write"]
out = os.environ.get("OUT") or os.path.join(folder, "..", "prof")
os.makedirs(out, exist_ok=True)
def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**30
peak = [0.0]
def sampler():
    while True:
        peak[0] = max(peak[0], rss()); time.sleep(0.05)
threading.Thread(target=sampler, daemon=True).start()
T0 = time.monotonic()
def stage(name, f):
    w, c = time.monotonic(), time.process_time()
    out = f()
    if os.environ.get('TRIM'):
        import ctypes, gc; gc.collect(); ctypes.CDLL("libc.so.6").malloc_trim(0)
    print(f"{name:28s} rss {rss():.2f} wall {time.monotonic()-w:6.1f} s  cpu {time.process_time()-c:6.1f} s  peak so far {peak[0]:.2f} GiB  load {os.getloadavg()[0]:.2f}", flush=True)
    return out
import numpy as np
if os.environ.get('REVIEW_CHUNK'):
    from bayes_rmab.inference import design
    design.choose_review_queries.__kwdefaults__['chunk_elements'] = 2**int(os.environ['REVIEW_CHUNK'])
from bayes_rmab.core.data import load_dataset
from bayes_rmab.workflow.cli import _load_posterior
from bayes_rmab.workflow.pipeline import reviewed_in_full, plan_next_week, current_rule_plan
dataset = stage("load dataset", lambda: load_dataset(f"{folder}/data.nc"))
result = stage("load posterior", lambda: _load_posterior(f"{folder}/posterior.nc"))
if os.environ.get("ONCE", "1") == "1":
    try:
        from bayes_rmab.workflow.pipeline import _DrawsOnce  # run7's: the draws read from the file once
        result = _DrawsOnce(result)
    except ImportError:  # the code before run7
        pass
rd = stage("reward_draws()", lambda: np.asarray(result.reward_draws()))
td = stage("transition_draws()", lambda: result.transition_draws())
print("reward draws", rd.shape, rd.dtype, "transitions", None if td is None else (td.shape, td.dtype), result.idata.posterior.attrs.get("kind"))
ppc = plan = questions = None
if "ppc" in what:
    from bayes_rmab.inference.ppc import posterior_predictive_check
    checked = reviewed_in_full(dataset)
    ppc = stage("ppc (200 simulations)", lambda: posterior_predictive_check(result, checked, num_draws=200, seed=0))
    if "ppc2" in what:
        stage("ppc again (compiled)", lambda: posterior_predictive_check(result, checked, num_draws=200, seed=0))
    np.save(f"{out}/ppc_simulated_{os.environ.get('TAG','x')}.npy", ppc.simulated)
if "plan" in what:
    plan = stage("plan", lambda: plan_next_week(dataset, result, seed=0))
if "review" in what:
    from bayes_rmab.workflow.review import next_reviews
    questions = stage("review questions", lambda: next_reviews(dataset, result, queries=5, seed=0, max_draws=200, scenarios=4).table)
tag = os.environ.get('TAG', 'x')
if plan is not None:
    plan.table.to_csv(f"{out}/plan_{tag}.csv", index=False, float_format="%.17g")
if questions is not None:
    questions.to_csv(f"{out}/questions_{tag}.csv", index=False)
if "write" in what:
    from bayes_rmab.workflow.report_html import write_report
    stage("write report", lambda: write_report(f"{out}/report_{os.environ.get('TAG','x')}.html", result, dataset, ppc=ppc, plan=plan,
          current_rule_plan=current_rule_plan(dataset), overwrite=True, reviews=questions))
print(f"total wall {time.monotonic()-T0:.1f} s cpu {time.process_time():.1f} s (user+sys {sum(resource.getrusage(resource.RUSAGE_SELF)[:2]):.1f}) peak {peak[0]:.2f} GiB")
