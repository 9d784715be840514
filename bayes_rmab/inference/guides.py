"""A variational family for per-arm posteriors: one full Gaussian block per arm, O(N).

With uncertain transitions an arm's reward parameters and its transition rows are strongly
correlated (the data mostly see their product, the Whittle index), and a mean-field Gaussian
(`AutoNormal`) cannot express that, so its intervals are too narrow.  A full multivariate normal over
everything (`AutoMultivariateNormal`) can, at O((N d)^2) memory.  `AutoArmBlockNormal` keeps each
arm's unconstrained parameters jointly Gaussian with their own Cholesky factor ``(N, d, d)`` and the
remaining (group-level) sites mean-field: memory and time O(N d^2).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from numpyro.distributions import constraints
from numpyro.distributions.transforms import Transform
from numpyro.infer.autoguide import AutoContinuous
from numpyro.infer.initialization import init_to_median

__all__ = ["AutoArmBlockNormal", "AutoArmStructuredNormal"]


class AutoArmBlockNormal(AutoContinuous):
    """A Gaussian in the unconstrained space, block-diagonal over arms.

    Parameters
    ----------
    model : a NumPyro model
    arm_sites : names of the sites whose leading axis is the arm axis (N); their unconstrained values
        of one arm form that arm's block.  Every other latent site gets its own mean-field Normal.
    n_arms : N
    init_loc_fn, init_scale : as for NumPyro's autoguides
    """

    def __init__(self, model, *, arm_sites, n_arms, prefix="auto", init_loc_fn=init_to_median, init_scale=0.1):
        self.arm_sites = tuple(arm_sites)
        self.n_arms = int(n_arms)
        if not init_scale > 0:
            raise ValueError(f"init_scale must be positive; got {init_scale!r}")
        self._init_scale = init_scale
        super().__init__(model, prefix=prefix, init_loc_fn=init_loc_fn)

    def _setup_prototype(self, *args, **kwargs):
        super()._setup_prototype(*args, **kwargs)
        # which flat position of the latent vector belongs to which arm (or to none: -1)
        owners = {}
        for name, value in self._init_locs.items():
            shape = np.shape(value)
            if name in self.arm_sites:
                if not shape or shape[0] != self.n_arms:
                    raise ValueError(f"site {name!r} has unconstrained shape {shape}; an arm site needs a leading axis N={self.n_arms}")
                owners[name] = np.broadcast_to(np.arange(self.n_arms).reshape((-1,) + (1,) * (len(shape) - 1)), shape)
            else:
                owners[name] = np.full(shape, -1)
        # the order of `ravel_pytree` (leaves in tree order, each raveled), in NumPy: this runs under jit
        owner = np.concatenate([np.ravel(leaf) for leaf in jax.tree_util.tree_leaves(owners)]).astype(np.int64)
        in_arm = owner >= 0
        if in_arm.sum() % self.n_arms:
            raise ValueError("the arm sites do not hold the same number of unconstrained values for every arm")
        # block order: arm 0's values, arm 1's, ..., then the global ones; stable, so a site's values keep their order
        self._order = np.concatenate([np.flatnonzero(in_arm)[np.argsort(owner[in_arm], kind="stable")],
                                      np.flatnonzero(~in_arm)])
        self._block_size = int(in_arm.sum() // self.n_arms)

    def _blocks(self, flat):
        """Flat latent (..., L) in the model's order -> (arm blocks (..., N, d), globals (..., G))."""
        ordered = flat[..., self._order]
        split = self.n_arms * self._block_size
        return ordered[..., :split].reshape(flat.shape[:-1] + (self.n_arms, self._block_size)), ordered[..., split:]

    def _flat(self, blocks, globals_):
        ordered = jnp.concatenate([blocks.reshape(blocks.shape[:-2] + (-1,)), globals_], axis=-1)
        return jnp.zeros_like(ordered).at[..., self._order].set(ordered)

    def _parameters(self):
        init_blocks, init_globals = self._blocks(self._init_latent)
        eye = jnp.broadcast_to(jnp.eye(self._block_size), (self.n_arms, self._block_size, self._block_size))
        return (
            numpyro.param(f"{self.prefix}_block_loc", init_blocks),
            numpyro.param(f"{self.prefix}_block_scale_tril", self._init_scale * eye,
                          constraint=constraints.scaled_unit_lower_cholesky),
            numpyro.param(f"{self.prefix}_global_loc", init_globals),
            numpyro.param(f"{self.prefix}_global_scale", jnp.full(init_globals.shape, self._init_scale),
                          constraint=constraints.softplus_positive),
        )

    def _get_posterior(self):
        return self._posterior(*self._parameters())

    def _posterior(self, block_loc, block_scale_tril, global_loc, global_scale):
        base = dist.Normal(jnp.zeros(self.latent_dim), 1.0).to_event(1)
        return dist.TransformedDistribution(base, _BlockAffine(self, block_loc, block_scale_tril, global_loc, global_scale))

    def _values(self, params):
        return tuple(params[f"{self.prefix}_{name}"] for name in ("block_loc", "block_scale_tril", "global_loc", "global_scale"))

    def get_base_dist(self):
        return dist.Normal(jnp.zeros(self.latent_dim), 1.0).to_event(1)

    def get_transform(self, params):
        return _BlockAffine(self, *self._values(params))

    def get_posterior(self, params):
        return self._posterior(*self._values(params))

    def median(self, params):
        block_loc, _, global_loc, _ = self._values(params)
        return self._unpack_and_constrain(self._flat(block_loc, global_loc), params)

    # --- per-arm pieces, on flat latent vectors (..., L) in the model's order (`bayes_rmab.inference.importance`)
    def split(self, flat):
        """Flat latent (..., L) -> (arm blocks (..., N, d), group-level values (..., G))."""
        return self._blocks(flat)

    def join(self, blocks, globals_):
        """Inverse of `split`."""
        return self._flat(blocks, globals_)

    def arm_conditionals(self, params, globals_):
        """Each arm block's Gaussian given the group-level values: (loc (..., N, d), scale_tril (N, d, d))."""
        block_loc, block_scale_tril, _, _ = self._values(params)
        return jnp.broadcast_to(block_loc, globals_.shape[:-1] + block_loc.shape), block_scale_tril

    def global_values(self, params, standard):
        """Group-level values (..., G) from standard normals (..., G)."""
        _, _, global_loc, global_scale = self._values(params)
        return global_loc + global_scale * standard

    def global_log_density(self, params, globals_):
        """log q of the group-level values (..., G) -> (...)."""
        _, _, global_loc, global_scale = self._values(params)
        return jnp.sum(dist.Normal(global_loc, global_scale).log_prob(globals_), axis=-1)


class _BlockAffine(Transform):
    """Standard normals (L,) -> the latent vector: per-arm ``loc + L eps``, global ``loc + scale eps``."""

    domain = constraints.real_vector
    codomain = constraints.real_vector

    def __init__(self, guide, block_loc, block_scale_tril, global_loc, global_scale):
        self.guide = guide
        self.block_loc, self.block_scale_tril = block_loc, block_scale_tril
        self.global_loc, self.global_scale = global_loc, global_scale

    def __call__(self, x):
        blocks, globals_ = self.guide._blocks(x)
        blocks = self.block_loc + jnp.einsum("nij,...nj->...ni", self.block_scale_tril, blocks)
        return self.guide._flat(blocks, self.global_loc + self.global_scale * globals_)

    def _inverse(self, y):
        blocks, globals_ = self.guide._blocks(y)
        centred = (blocks - self.block_loc)[..., None]  # (..., N, d, 1)
        tril = jnp.broadcast_to(self.block_scale_tril, centred.shape[:-1] + centred.shape[-2:-1])
        solved = jax.scipy.linalg.solve_triangular(tril, centred, lower=True)[..., 0]
        return self.guide._flat(solved, (globals_ - self.global_loc) / self.global_scale)

    def log_abs_det_jacobian(self, x, y, intermediates=None):
        diagonal = jnp.diagonal(self.block_scale_tril, axis1=-2, axis2=-1)
        total = jnp.sum(jnp.log(jnp.abs(diagonal))) + jnp.sum(jnp.log(self.global_scale))
        return jnp.broadcast_to(total, jnp.shape(x)[:-1])

    def tree_flatten(self):
        raise NotImplementedError("_BlockAffine is built inside the guide, never passed through jit")


class AutoArmStructuredNormal(AutoArmBlockNormal):
    """`AutoArmBlockNormal` with the group-level sites jointly Gaussian (a full covariance: they are
    few) and each arm block's location and scale moving with them.

    With standard normals ``e``::

        globals = loc_g + L_g e_g
        block_i = exp(D_i e_g) * (loc_i + C_i e_g + L_i e_i)        (elementwise exp and product)

    Given the group level an arm block is Gaussian, its mean and its scales (log-)linear in the
    group level's standard coordinates ``e_g``; the precision couples each arm to the group level only
    (not to other arms), so memory and time stay O(N d (d + G)) for d values per arm and G group-level
    ones.  Why: the models write an arm's parameters non-centred, ``u_i = mu + sigma z_i`` with ``z_i``
    the sampled site.  Where an arm's data pin ``u_i`` (or bound it: an arm the experts always call),
    ``z_i = (u_i - mu) / sigma`` has a mean and a scale that follow the group level, and a guide whose
    arm blocks cannot follow it squeezes the group spread to zero (measured: a group's spread of 0.05
    against NUTS's 0.38 on a programme of 45 arms).  ``D = C = 0`` is the non-centred guide; ``D_i =
    -d log sigma / d e_g``, ``C_i = -d mu / d e_g`` the centred one, to first order.  Mean-field
    group-level sites also make their intervals too narrow wherever the posterior correlates them
    (a group's reward level against its call effect).  ``C`` and ``D`` start at zero, ``L_g`` at
    ``init_scale I``.
    """

    _NAMES = ("block_loc", "block_scale_tril", "block_coupling", "block_log_scale_coupling", "global_loc",
              "global_scale_tril")

    def _parameters(self):
        init_blocks, init_globals = self._blocks(self._init_latent)
        size, n_global = self._block_size, init_globals.shape[-1]
        eye = jnp.broadcast_to(jnp.eye(size), (self.n_arms, size, size))
        return (
            numpyro.param(f"{self.prefix}_block_loc", init_blocks),
            numpyro.param(f"{self.prefix}_block_scale_tril", self._init_scale * eye,
                          constraint=constraints.scaled_unit_lower_cholesky),
            numpyro.param(f"{self.prefix}_block_coupling", jnp.zeros((self.n_arms, size, n_global))),
            numpyro.param(f"{self.prefix}_block_log_scale_coupling", jnp.zeros((self.n_arms, size, n_global))),
            numpyro.param(f"{self.prefix}_global_loc", init_globals),
            numpyro.param(f"{self.prefix}_global_scale_tril", self._init_scale * jnp.eye(n_global),
                          constraint=constraints.scaled_unit_lower_cholesky),
        )

    def _posterior(self, *values):
        base = dist.Normal(jnp.zeros(self.latent_dim), 1.0).to_event(1)
        return dist.TransformedDistribution(base, _StructuredAffine(self, *values))

    def _values(self, params):
        return tuple(params[f"{self.prefix}_{name}"] for name in self._NAMES)

    def get_transform(self, params):
        return _StructuredAffine(self, *self._values(params))

    def median(self, params):
        block_loc, _, _, _, global_loc, _ = self._values(params)
        return self._unpack_and_constrain(self._flat(block_loc, global_loc), params)

    def _standard_globals(self, params, globals_):
        global_loc, global_scale_tril = self._values(params)[4:]
        centred = (globals_ - global_loc)[..., None]
        tril = jnp.broadcast_to(global_scale_tril, centred.shape[:-2] + global_scale_tril.shape)
        return jax.scipy.linalg.solve_triangular(tril, centred, lower=True)[..., 0]

    def global_values(self, params, standard):
        global_loc, global_scale_tril = self._values(params)[4:]
        return global_loc + jnp.einsum("gh,...h->...g", global_scale_tril, standard)

    def arm_conditionals(self, params, globals_):
        return _arm_conditionals(*self._values(params)[:4], self._standard_globals(params, globals_))

    def global_log_density(self, params, globals_):
        global_loc, global_scale_tril = self._values(params)[4:]
        if global_loc.shape[-1] == 0:
            return jnp.zeros(globals_.shape[:-1])
        return dist.MultivariateNormal(global_loc, scale_tril=global_scale_tril).log_prob(globals_)


def _arm_conditionals(block_loc, block_scale_tril, coupling, log_scale_coupling, standard_globals):
    """Every arm block's Gaussian given the group level's standard coordinates (..., G):
    (loc (..., N, d), scale_tril (..., N, d, d))."""
    scale = jnp.exp(jnp.einsum("ndg,...g->...nd", log_scale_coupling, standard_globals))  # (..., N, d)
    loc = scale * (block_loc + jnp.einsum("ndg,...g->...nd", coupling, standard_globals))
    return loc, scale[..., None] * block_scale_tril


class _StructuredAffine(Transform):
    """Standard normals (L,) -> the latent vector (`AutoArmStructuredNormal`); lower triangular with
    the globals first, so its log-determinant is that of ``L_g`` plus, per arm, that of
    ``diag(exp(D_i e_g)) L_i``."""

    domain = constraints.real_vector
    codomain = constraints.real_vector

    def __init__(self, guide, block_loc, block_scale_tril, block_coupling, block_log_scale_coupling, global_loc,
                 global_scale_tril):
        self.guide = guide
        self.blocks = (block_loc, block_scale_tril, block_coupling, block_log_scale_coupling)
        self.global_loc, self.global_scale_tril = global_loc, global_scale_tril

    def __call__(self, x):
        blocks, standard_globals = self.guide._blocks(x)
        loc, scale_tril = _arm_conditionals(*self.blocks, standard_globals)
        blocks = loc + jnp.einsum("...nij,...nj->...ni", scale_tril, blocks)
        globals_ = self.global_loc + jnp.einsum("gh,...h->...g", self.global_scale_tril, standard_globals)
        return self.guide._flat(blocks, globals_)

    def _inverse(self, y):
        blocks, globals_ = self.guide._blocks(y)
        centred = (globals_ - self.global_loc)[..., None]
        global_tril = jnp.broadcast_to(self.global_scale_tril, centred.shape[:-2] + self.global_scale_tril.shape)
        standard_globals = jax.scipy.linalg.solve_triangular(global_tril, centred, lower=True)[..., 0]
        loc, scale_tril = _arm_conditionals(*self.blocks, standard_globals)
        solved = jax.scipy.linalg.solve_triangular(scale_tril, (blocks - loc)[..., None], lower=True)[..., 0]
        return self.guide._flat(solved, standard_globals)

    def log_abs_det_jacobian(self, x, y, intermediates=None):
        _, standard_globals = self.guide._blocks(x)
        block_scale_tril, log_scale_coupling = self.blocks[1], self.blocks[3]
        total = jnp.sum(jnp.log(jnp.abs(jnp.diagonal(block_scale_tril, axis1=-2, axis2=-1))))
        total = total + jnp.sum(jnp.log(jnp.abs(jnp.diagonal(self.global_scale_tril))))
        # the arms' scales exp(D_i e_g): sum over arms and values of D_i e_g
        return total + jnp.einsum("ndg,...g->...", log_scale_coupling, standard_globals)

    def tree_flatten(self):
        raise NotImplementedError("_StructuredAffine is built inside the guide, never passed through jit")
