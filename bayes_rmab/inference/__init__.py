"""Inference: the models' shared helpers, the fitting methods (MAP as DF-IRL, VI, NUTS), transition uncertainty and diagnostics."""
