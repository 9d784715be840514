"""bayes-rmab: a posterior over per-beneficiary rewards of a restless multi-armed bandit from expert trajectories.

The public names are imported on first use (PEP 562), not with the package, so that ``bayes-rmab --help``
and the command line's input errors answer without importing JAX, NumPyro and ArviZ (seconds of start-up).
"""

import importlib

# module -> the public names it defines; every name here is in __all__ and the other way round
_DEFINED_IN = {
    "bayes_rmab.core.data": ("RMABDataset", "load_dataset", "save_dataset"),
    "bayes_rmab.inference.diagnostics": ("Problem", "Verdict", "verdict"),
    "bayes_rmab.inference.dfirl": ("DFIRLInfo", "DFIRLState", "STOP_REASONS", "dfirl_init", "dfirl_rewards", "dfirl_run", "dfirl_step"),
    "bayes_rmab.inference.fitting": ("fit",),
    "bayes_rmab.inference.results": ("FitResult", "FitWarning", "load_fit"),
    "bayes_rmab.core.likelihood": ("ExpertData", "expert_data", "expert_factor", "log_likelihood", "trajectory_log_likelihood"),
    "bayes_rmab.baseline.maxent": ("MaxEntResult", "maxent_irl"),
    "bayes_rmab.inference.methods": ("MAP", "NUTS", "VI"),
    "bayes_rmab.core.metrics": (
        "PolicyValue", "inverted_fraction", "normalised_value", "policy_value", "reward_difference_error", "soft_k_l2",
        "soft_k_l2_callback",
    ),
    "bayes_rmab.inference.modelling": ("ModelContext", "load_model", "rewards_from_increments"),
    "bayes_rmab.inference.ppc": ("PPCResult", "posterior_predictive_check"),
    "bayes_rmab.core.problem": ("RMAB", "Trajectories"),
    "bayes_rmab.core.simulate": ("random_rewards", "random_rmab", "rollout"),
    "bayes_rmab.inference.uncertain_transitions": ("CutTransitions",),
    "bayes_rmab.inference.storage": ("Storage",),
    "bayes_rmab.inference.memory": ("MemoryRefusal",),
    "bayes_rmab.core.topk": ("k_subset_log_prob", "soft_topk"),
    "bayes_rmab.core.whittle": ("WhittleResult", "non_indexable_arms", "whittle", "whittle_indices"),
    "bayes_rmab.workflow.ingest": ("read_logs", "simulate_call_logs"),
    "bayes_rmab.inference.design": ("Design", "QueryScores", "call_probabilities", "choose_queries", "next_week_top_k",
                                    "query_scores"),
    "bayes_rmab.workflow.review": ("ReviewForm", "add_reviews", "next_reviews"),
    "bayes_rmab.workflow.pipeline": (
        "DecisionsFile", "EditWeeks", "IdealPatterns", "ReportOutputs", "build_dataset", "current_rule_plan",
        "default_method", "default_model", "last_states", "plan_next_week", "write_outputs",
    ),
}
_MODULE_OF = {name: module for module, names in _DEFINED_IN.items() for name in names}


def __getattr__(name):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'bayes_rmab' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # once: later look-ups do not come here
    return value


def __dir__():
    return sorted(set(globals()) | set(_MODULE_OF))


__version__ = "0.1.0"

__all__ = [
    # the problem and its data
    "RMAB",
    "Trajectories",
    "RMABDataset",
    "save_dataset",
    "load_dataset",
    # the differentiable core
    "whittle",
    "whittle_indices",
    "WhittleResult",
    "non_indexable_arms",
    "soft_topk",
    "k_subset_log_prob",
    "ExpertData",
    "expert_data",
    "log_likelihood",
    "trajectory_log_likelihood",
    "expert_factor",
    # inference
    "fit",
    "Storage",
    "MemoryRefusal",
    "MAP",
    "VI",
    "NUTS",
    "CutTransitions",
    "FitResult",
    "FitWarning",
    "load_fit",
    "Problem",
    "Verdict",
    "verdict",
    "ModelContext",
    "load_model",
    "rewards_from_increments",
    "posterior_predictive_check",
    "PPCResult",
    # the DF-IRL kernel (what MAP runs), for loops of one's own
    "dfirl_init",
    "dfirl_step",
    "dfirl_run",
    "dfirl_rewards",
    "DFIRLState",
    "DFIRLInfo",
    "STOP_REASONS",
    # the Max-Entropy IRL baseline
    "maxent_irl",
    "MaxEntResult",
    # synthetic data and metrics
    "random_rmab",
    "random_rewards",
    "rollout",
    "simulate_call_logs",
    "soft_k_l2",
    "soft_k_l2_callback",
    "reward_difference_error",
    "inverted_fraction",
    "policy_value",
    "normalised_value",
    "PolicyValue",
    # the public-health workflow: call logs to a dataset, the report and next week's calls
    "read_logs",
    "build_dataset",
    "EditWeeks",
    "IdealPatterns",
    "DecisionsFile",
    "default_method",
    "default_model",
    "last_states",
    "plan_next_week",
    "current_rule_plan",
    "write_outputs",
    "ReportOutputs",
    # asking the experts where it matters: the review design, the form and its answers
    "call_probabilities",
    "next_week_top_k",
    "query_scores",
    "choose_queries",
    "QueryScores",
    "Design",
    "next_reviews",
    "add_reviews",
    "ReviewForm",
]
