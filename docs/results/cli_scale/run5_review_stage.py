"""The report's review stage alone, in its own process: time, peak RSS before/after, the picks.
python review_stage.py data.nc posterior.nc out.json   (PYTHONPATH selects the code: old or new)"""
import json, resource, sys, time
import numpy as np
from bayes_rmab.core.data import load_dataset
from bayes_rmab.inference.fitting import load_fit
from bayes_rmab.workflow.review import next_reviews
import bayes_rmab
dataset = load_dataset(sys.argv[1]); result = load_fit(sys.argv[2])
result.reward_draws(); result.transition_draws()
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
start = time.perf_counter()
form = next_reviews(dataset, result, queries=5, seed=0, max_draws=200, scenarios=4)  # as write_outputs calls it
seconds = time.perf_counter() - start
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
d = form.design
json.dump(dict(code=bayes_rmab.__file__, seconds=seconds, peak_mib_before=before, peak_mib_after=peak,
               queries=d.queries.tolist(), information=d.information.tolist(), uncertainty=d.uncertainty.tolist(),
               decision=d.decision.tolist(), call_probability=d.call_probability.tolist(),
               ids=[str(x) for x in form.table["id"]], weeks=[str(x) for x in form.table["week"]]),
          open(sys.argv[3], "w"), indent=1)
print(open(sys.argv[3]).read())
