"""NumPyro's ``Trace_ELBO`` with its sites' terms added in one fixed order.

NumPyro (0.22) forms the ELBO as a sum over ``set(model sites) | set(guide sites)``, and a set of
strings iterates in an order that depends on Python's string hashing, which is randomised per
process (``PYTHONHASHSEED``).  The compiled program is then not the same from one process to
the next: the floating-point sum changes in its last bits, and, with the arm axis split over several
processes (`jax.distributed`), XLA combines the cross-process reductions in a different order on each
process and gloo aborts on the first mismatched message ("Received data size doesn't match expected
size").  `OrderedTraceELBO` asks NumPyro for the terms site by site (``sum_sites=False``) and adds
them in sorted name order, so every process traces the same program.  The terms are NumPyro's own.
"""

from __future__ import annotations

import jax.numpy as jnp
from numpyro.infer import Trace_ELBO

__all__ = ["OrderedTraceELBO"]


class OrderedTraceELBO(Trace_ELBO):
    """``Trace_ELBO`` whose loss (negative ELBO, a scalar) adds the sites' terms in sorted name order."""

    def __init__(self, num_particles: int = 1):
        super().__init__(num_particles=num_particles, sum_sites=False)

    def loss_with_mutable_state(self, *args, **kwargs):
        out = super().loss_with_mutable_state(*args, **kwargs)
        terms = out["loss"]  # site name -> its term of the negative ELBO
        return {**out, "loss": sum((terms[name] for name in sorted(terms)), start=jnp.array(0.0))}
