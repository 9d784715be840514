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

__all__ = ["AutoArmBlockNormal"]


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

