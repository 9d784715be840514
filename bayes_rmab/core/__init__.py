"""The RMAB core: the problem, its data, exact Whittle indices, top-k selection, the expert likelihood, simulation and metrics."""
