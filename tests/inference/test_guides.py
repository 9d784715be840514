"""The per-arm guides: the block Gaussian against a posterior known in closed form, the coupled one
against its own transform.

References: a model whose posterior is exactly Gaussian (per-arm correlated pair, plus a global
site), so the ELBO's optimum in a family that contains it is that Gaussian: the guide's per-arm
means and covariances must match the closed form (tolerances sized by the optimiser's noise); for
`AutoArmCoupledNormal`, the change of variables computed with a dense Jacobian, and which blocks move
when one group's coordinates move.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import numpyro
import numpyro.distributions as dist
from numpyro.infer import SVI, Trace_ELBO
from numpyro.optim import Adam

from bayes_rmab.inference.guides import AutoArmBlockNormal
from bayes_rmab.inference.importance import block_log_density

N = 3
COVARIANCE = np.array([[1.0, 0.8], [0.8, 1.0]]) * 0.25  # each arm's posterior covariance of (a, b)


def model(shift):
    with numpyro.plate("arm", N):
        a = numpyro.sample("a", dist.Normal(0.0, 10.0))
    b = numpyro.sample("b", dist.Normal(0.0, 10.0).expand([N, 1]).to_event(2))
    numpyro.sample("g", dist.Normal(0.0, 1.0))
    # a likelihood that pins (a_i, b_i) to N(shift_i, COVARIANCE), up to the flat priors' tiny pull
    pair = jnp.stack([a, b[:, 0]], -1)
    numpyro.factor("pair", dist.MultivariateNormal(shift, COVARIANCE).log_prob(pair).sum())


@pytest.mark.slow  # statistical, about 15 s: the guide itself runs in every default VI fit of the suite
def test_block_guide_recovers_per_arm_correlation():
    shift = jnp.asarray(np.random.default_rng(0).normal(size=(N, 2)))
    guide = AutoArmBlockNormal(model, arm_sites=("a", "b"), n_arms=N)
    svi = SVI(model, guide, Adam(lambda step: 0.05 * 0.998**step), Trace_ELBO(num_particles=4))  # a decaying step settles
    result = svi.run(jax.random.key(0), 2500, shift, progress_bar=False)
    draws = guide.sample_posterior(jax.random.key(1), result.params, sample_shape=(20000,))
    pair = np.stack([draws["a"], draws["b"][..., 0]], -1)  # (D, N, 2)
    # prior variance 100 barely moves the answer: posterior precision = COV^-1 + I/100
    exact = np.linalg.inv(np.linalg.inv(COVARIANCE) + np.eye(2) / 100)
    exact_mean = (exact @ np.linalg.inv(COVARIANCE) @ np.asarray(shift).T).T
    np.testing.assert_allclose(pair.mean(0), exact_mean, atol=0.03)
    for arm in range(N):
        np.testing.assert_allclose(np.cov(pair[:, arm].T), exact, atol=0.03)
    assert np.corrcoef(pair[:, 0].T)[0, 1] > 0.7  # mean-field would give 0
    np.testing.assert_allclose(np.std(draws["g"]), 1.0, atol=0.1)
    median = guide.median(result.params)
    np.testing.assert_allclose(median["a"], exact_mean[:, 0], atol=0.03)


def grouped_model():
    """Four arms in two groups; ``h`` (2 groups x 2) is per group, ``g`` shared by both."""
    numpyro.sample("g", dist.Normal(0.0, 1.0))
    numpyro.sample("h", dist.Normal(0.0, 1.0).expand([2, 2]).to_event(2))
    with numpyro.plate("arm", 4):
        numpyro.sample("a", dist.Normal(0.0, 1.0))
        numpyro.sample("b", dist.Normal(0.0, 1.0).expand([2]).to_event(1))


GROUPS = np.array([0, 1, 1, 0])


@pytest.fixture(scope="module")
def coupled():
    """A coupled guide at random parameters (every coupling non-zero)."""
    from bayes_rmab.inference.guides import AutoArmCoupledNormal

    guide = AutoArmCoupledNormal(grouped_model, arm_sites=("a", "b"), n_arms=4, groups=GROUPS, group_sites=("h",))
    svi = SVI(grouped_model, guide, Adam(0.01), Trace_ELBO())
    params = svi.get_params(svi.init(jax.random.key(0)))
    rng = np.random.default_rng(1)
    params = {name: (value + 0.5 * rng.normal(size=value.shape) if not name.endswith("scale_tril") else
                     value * np.exp(0.3 * rng.normal(size=value.shape[:-1]))[..., None] + np.tril(0.2 * rng.normal(size=value.shape), -1))
              for name, value in params.items()}
    return guide, {name: jnp.asarray(value) for name, value in params.items()}


def test_coupled_guide_density_is_its_transform_s(coupled):
    """Reference: the base density of the inverse draw minus the log-determinant of the transform's
    dense Jacobian (``jax.jacfwd`` and ``slogdet``, not the guide's triangular formula); and the
    guide's pieces (group level plus each arm given it) add up to the same density.  Float64, 1e-9."""
    guide, params = coupled
    transform, posterior = guide.get_transform(params), guide.get_posterior(params)
    standard = jax.random.normal(jax.random.key(2), (5, guide.latent_dim))
    draws = transform(standard)
    np.testing.assert_allclose(transform.inv(draws), standard, atol=1e-10)
    log_det = np.linalg.slogdet(np.asarray(jax.jit(jax.vmap(jax.jacfwd(transform)))(standard)))[1]
    want = dist.Normal(0.0, 1.0).log_prob(standard).sum(-1) - log_det
    np.testing.assert_allclose(posterior.log_prob(draws), want, rtol=1e-9)
    blocks, globals_ = guide.split(draws)
    loc, scale_tril = guide.arm_conditionals(params, globals_)
    pieces = block_log_density(blocks, loc, scale_tril).sum(-1) + guide.global_log_density(params, globals_)
    np.testing.assert_allclose(pieces, want, rtol=1e-9)


def test_coupled_blocks_move_with_their_own_group_only(coupled):
    """Moving group 1's coordinates of ``h`` moves the blocks (mean and scale) of arms 1 and 2 only;
    moving the shared ``g`` moves every block."""
    guide, params = coupled

    def marker(name, index):  # a unit vector of the latent at one site's coordinates, raveled as NumPyro ravels
        values = {site: np.zeros(np.shape(value)) for site, value in guide._init_locs.items()}
        values[name][index] = 1.0
        return guide.split(jnp.concatenate([jnp.ravel(values[site]) for site in guide._init_locs]))[1]

    _, globals_ = guide.split(guide.get_posterior(params).sample(jax.random.key(3)))
    loc, scale = guide.arm_conditionals(params, globals_)
    for mask, moved in ((marker("h", 1), GROUPS == 1), (marker("g", ()), np.ones(4, bool))):
        loc_after, scale_after = guide.arm_conditionals(params, globals_ + 0.7 * mask)
        changed = np.any(np.abs(loc_after - loc) > 1e-12, -1) & np.any(np.abs(scale_after - scale) > 1e-12, (-2, -1))
        unchanged = np.all(np.abs(loc_after - loc) < 1e-12, -1) & np.all(np.abs(scale_after - scale) < 1e-12, (-2, -1))
        np.testing.assert_array_equal(changed, moved)
        np.testing.assert_array_equal(unchanged, ~moved)


@pytest.mark.parametrize("name", ["arm_blocks", "coupled"])
def test_blocks_hold_their_own_arms_coordinates_in_the_models_site_order(name):
    """A model whose sites are not in sorted order (``z`` first, then ``a_rows``, as the hierarchical
    reward model samples ``z`` before the transition prior's ``transitions_*``), set up outside jit
    (NumPyro then keeps the model's order): a unit in block i, coordinate j, unpacks into arm i of an arm
    site and nowhere else, and a unit in the group-level values into a group-level site.  With the
    sites' positions taken in sorted site names (before), both guides fail it: their blocks mixed arms
    and group-level values (on the 12-arm test fit with hierarchical transitions, block 0 held arm 4's
    ``z``)."""
    from bayes_rmab.inference.guides import AutoArmCoupledNormal

    n = 6

    def unsorted(groups):
        with numpyro.plate("arm", n):
            z = numpyro.sample("z", dist.Normal(0.0, 1.0))
        mu = numpyro.sample("mu", dist.Normal(0.0, 1.0).expand([2]).to_event(1))
        rows = numpyro.sample("a_rows", dist.Normal(0.0, 1.0).expand([n, 2]).to_event(2))
        numpyro.factor("data", -0.5 * jnp.sum((z + rows.sum(-1) - mu[groups]) ** 2))

    groups = np.arange(n) % 2
    sites = dict(arm_sites=("z", "a_rows"), n_arms=n)
    guide = (AutoArmBlockNormal(unsorted, **sites) if name == "arm_blocks"
             else AutoArmCoupledNormal(unsorted, groups=groups, group_sites=("mu",), **sites))
    SVI(unsorted, guide, Adam(0.01), Trace_ELBO()).init(jax.random.key(0), groups)
    assert list(guide._init_locs) == ["z", "mu", "a_rows"]
    blocks, globals_ = guide.split(guide._init_latent)
    for arm in range(n):
        for coordinate in range(blocks.shape[-1]):
            unit = jnp.zeros_like(blocks).at[arm, coordinate].set(1.0)
            values = guide._unpack_latent(guide.join(unit, jnp.zeros_like(globals_)))
            assert not np.any(values["mu"])
            for site in ("z", "a_rows"):
                others = np.delete(np.asarray(values[site]), arm, axis=0)
                assert not np.any(others), (arm, coordinate, site)
            assert np.count_nonzero(values["z"][arm]) + np.count_nonzero(values["a_rows"][arm]) == 1
    for k in range(globals_.shape[-1]):
        values = guide._unpack_latent(guide.join(jnp.zeros_like(blocks), jnp.zeros_like(globals_).at[k].set(1.0)))
        assert np.count_nonzero(values["mu"]) == 1 and not np.any(values["z"]) and not np.any(values["a_rows"])
    # `split` (slices of each site's values) is the guide's block order as an index array (`_order`: arm
    # sites' values sorted stably by arm, then the others; a NumPy gather), with a batch axis; `join` its inverse
    flat = np.random.default_rng(0).normal(size=(2, guide._init_latent.shape[-1]))
    ordered = flat[:, guide._order]
    blocks, globals_ = guide.split(jnp.asarray(flat))
    np.testing.assert_array_equal(np.asarray(blocks).reshape(2, -1), ordered[:, :blocks.shape[-2] * blocks.shape[-1]])
    np.testing.assert_array_equal(np.asarray(globals_), ordered[:, blocks.shape[-2] * blocks.shape[-1]:])
    np.testing.assert_array_equal(np.asarray(guide.join(blocks, globals_)), flat)


def test_sliced_block_cholesky_is_numpyros_map():
    """The arm blocks' Cholesky factors (`_SlicedUnitCholesky`, slices for NumPyro's scatters) against
    NumPyro's own ``ScaledUnitLowerCholeskyTransform``: the same numbers and gradients, exactly (each
    entry is one value times 1 or a softplus, placed); the inverse NumPyro's."""
    from numpyro.distributions.transforms import ScaledUnitLowerCholeskyTransform, biject_to

    from bayes_rmab.inference.guides import _block_cholesky, _diagonal

    ours, numpyros = biject_to(_block_cholesky), ScaledUnitLowerCholeskyTransform()
    x = jnp.asarray(np.random.default_rng(1).normal(size=(4, 3, 15)))  # d = 5
    np.testing.assert_array_equal(ours(x), numpyros(x))
    loss = lambda transform: jax.grad(lambda v: jnp.sum(jnp.sin(transform(v)) * jnp.arange(25.0).reshape(5, 5)))(x)  # noqa: E731
    np.testing.assert_array_equal(loss(ours), loss(numpyros))
    np.testing.assert_allclose(ours.inv(ours(x)), x, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(_diagonal(ours(x)), jnp.diagonal(numpyros(x), axis1=-2, axis2=-1))
    assert biject_to(dist.constraints.scaled_unit_lower_cholesky).__class__ is ScaledUnitLowerCholeskyTransform
