"""Built-in model programs of bayes-rmab (installed as ``bayes_rmab.models``); see `bayes_rmab.inference.modelling`."""
