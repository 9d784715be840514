"""The public-health workflow: call logs to a dataset, experts' decisions, the demo cohort, the plan, the report and the command line."""
