"""`OrderedTraceELBO`: NumPyro's ELBO, compiled to one program whatever order a set of site names takes.

NumPyro's ``Trace_ELBO`` adds its sites' terms in the order ``set(...)`` iterates, which follows
Python's per-process string hashing; two processes of one distributed fit then compiled different
programs and gloo aborted on mismatched messages (`bayes_rmab.inference.elbo`).  Here the set that
NumPyro's ELBO module builds is replaced by one iterating in sorted, then reverse-sorted order (two
orders another hash seed could give), and the compiled programs are compared.
"""

from __future__ import annotations

import hashlib
import re

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import numpyro.infer.elbo as numpyro_elbo
import pytest
from numpyro.infer import SVI, Trace_ELBO
from numpyro.infer.autoguide import AutoNormal

from bayes_rmab.inference.elbo import OrderedTraceELBO


class SortedSet(set):
    """A set iterating in sorted name order (``reverse``: the opposite), ``union`` included."""

    reverse = False

    def union(self, *others):
        return type(self)(set(self).union(*others))

    def __iter__(self):
        return iter(sorted(set.__iter__(self), reverse=self.reverse))


class ReverseSortedSet(SortedSet):
    reverse = True


def model(y):
    shift = numpyro.sample("shift", dist.Normal(0.0, 1.0))
    spread = numpyro.sample("spread", dist.HalfNormal(1.0))
    with numpyro.plate("arm", y.shape[0]):
        level = numpyro.sample("level", dist.Normal(shift, spread))
        numpyro.sample("y", dist.Normal(level, 1.0), obs=y)


Y = jnp.linspace(-1.0, 1.0, 8)


def start():
    """The guide and its parameters at the start."""
    guide = AutoNormal(model)
    svi = SVI(model, guide, numpyro.optim.Adam(0.01), Trace_ELBO())
    return guide, svi.get_params(svi.init(jax.random.key(0), Y))


def compiled_loss(elbo):
    """(digest of the compiled loss without its metadata, the loss)."""
    guide, params = start()
    loss = jax.jit(lambda params: elbo.loss(jax.random.key(1), params, model, guide, Y))
    text = re.sub(r", metadata=\{[^}]*\}", "", loss.lower(params).compile().as_text())
    return hashlib.sha256(text.encode()).hexdigest(), float(loss(params))


@pytest.mark.parametrize("elbo", [OrderedTraceELBO, Trace_ELBO])
def test_compiled_elbo_and_set_order(monkeypatch, elbo):
    """Ours: one program under both orders.  NumPyro's: two (so this test could fail)."""
    programs, losses = {}, {}
    for order in (SortedSet, ReverseSortedSet):
        monkeypatch.setattr(numpyro_elbo, "set", order, raising=False)  # the module's name `set`, before builtins
        programs[order], losses[order] = compiled_loss(elbo())
    if elbo is OrderedTraceELBO:
        assert programs[SortedSet] == programs[ReverseSortedSet]
        assert losses[SortedSet] == losses[ReverseSortedSet]
    else:
        assert programs[SortedSet] != programs[ReverseSortedSet]
    np.testing.assert_allclose(losses[SortedSet], losses[ReverseSortedSet], rtol=1e-14)


def test_ordered_elbo_is_numpyros_loss():
    """The same terms, only added in another order: equal to rounding."""
    guide, params = start()
    key = jax.random.key(1)
    ours = OrderedTraceELBO().loss(key, params, model, guide, Y)
    theirs = Trace_ELBO().loss(key, params, model, guide, Y)
    np.testing.assert_allclose(ours, theirs, rtol=1e-14)
