"""Sample the resident memory of `bayes-rmab ingest` in one process; peak per phase (read_logs, the rest)."""
import sys, threading, time, os
folder, budget, out = sys.argv[1], sys.argv[2], sys.argv[3]
samples, phase = [], ["import"]
def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**30
stop = False
def sampler():
    while not stop:
        samples.append((time.monotonic(), rss(), phase[0])); time.sleep(0.05)
t0 = time.monotonic(); c0 = time.process_time()
threading.Thread(target=sampler, daemon=True).start()
import bayes_rmab.workflow.ingest as ingest
from bayes_rmab.workflow import cli
original = ingest.read_logs
def read_logs(*a, **k):
    phase[0] = "read_logs"; r = original(*a, **k); phase[0] = "after read_logs"; return r
ingest.read_logs = read_logs
code = cli.main(["ingest", f"{folder}/logs.csv", f"{folder}/beneficiaries.csv", "--budget", budget, "--out", out, "--force"])
phase[0] = "end"; time.sleep(0.2); stop = True
peaks = {}
for t, r, p in samples:
    a = peaks.setdefault(p, [t, t, r]); a[1] = t; a[2] = max(a[2], r)
for p, (a, b, r) in peaks.items():
    print(f"{p:16s} {a-t0:7.1f}..{b-t0:7.1f} s  peak RSS {r:.2f} GiB")
print(f"exit {code}; wall {time.monotonic()-t0:.1f} s cpu {time.process_time()-c0:.1f} s; load {os.getloadavg()}")
