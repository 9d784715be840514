"""`bayes_rmab.inference.vi`'s draws as `run_vi` makes them: a batch at a time onto the host."""

import jax
import numpy as np

from bayes_rmab.core.likelihood import expert_data
from bayes_rmab.core.simulate import random_rewards, random_rmab, rollout
from bayes_rmab.inference import vi
from bayes_rmab.inference.modelling import ModelContext, load_model


def test_draws_in_batches_are_vi_samples_draws(monkeypatch):
    """Reference: `vi_samples` (every draw in one program) at the same key and state; 5 draws in
    batches of 2 (the last one padded and cut), the per-arm site ``z`` left out."""
    n = 4
    problem = random_rmab(jax.random.key(0), n, 2, budget=1, discount=0.9)
    trajectories = rollout(jax.random.key(2), problem, random_rewards(jax.random.key(1), n, 2), n_trajectories=2,
                           horizon=3, temperature=0.1)
    data = expert_data(problem, trajectories)
    context = ModelContext(temperature=0.1, kind="bernoulli")
    spec = load_model("monotone")
    static = dict(model=spec.model, arm_sites=spec.arm_sites(data), group_sites=spec.group_sites(data),
                  arm_factors=spec.arm_factors(data))
    state = vi.vi_init(jax.random.key(3), data, context, spec.start_values(data, context), **static)
    key = jax.random.key(4)
    want = jax.device_get(vi.vi_samples(key, state, data, context, num_samples=5, **static))
    monkeypatch.setattr(vi, "_SAMPLE_BATCH_VALUES", 2 * n)  # batches of 2 draws
    got = vi._host_samples(key, state, data, context, 5, ("z",), static)
    assert set(got) == set(want) - {"z"} and {"rewards", "increments"} <= set(got)
    for name, value in got.items():
        assert isinstance(value, np.ndarray) and value.shape == want[name].shape
        np.testing.assert_allclose(value, want[name], rtol=1e-12, atol=1e-14)
