"""The plan of last round's 10^5 cohort and VI posterior, saved to compare codes and precisions (run7).

PYTHONPATH=CODE [JAX_ENABLE_X64=1] python run7_plan_rounding.py OUT   (FOLDER below: data.nc, posterior.nc)
writes OUT.npz (the call list, P(in top K), the index mean and 90% interval) and OUT.csv (plan.csv)."""
import os, sys
import numpy as np
from bayes_rmab.core.data import load_dataset
from bayes_rmab.workflow.cli import _load_posterior
from bayes_rmab.workflow.pipeline import plan_next_week
F = os.environ.get("FOLDER", "/work/scratch/s11/cli23/n100000")
plan = plan_next_week(load_dataset(f"{F}/data.nc"), _load_posterior(f"{F}/posterior.nc"), seed=0)
np.savez(sys.argv[1], called=plan.called, probability=plan.probability, mean=plan.index_mean, interval=plan.index_interval)
plan.to_csv(sys.argv[1] + ".csv", overwrite=True)
