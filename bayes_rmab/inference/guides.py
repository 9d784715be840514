"""A variational family for per-arm posteriors: one full Gaussian block per arm, O(N).

With uncertain transitions an arm's reward parameters and its transition rows are strongly
correlated (the data mostly see their product, the Whittle index), and a mean-field Gaussian
(`AutoNormal`) cannot express that, so its intervals are too narrow.  A full multivariate normal over
everything (`AutoMultivariateNormal`) can, at O((N d)^2) memory.  `AutoArmBlockNormal` keeps each
arm's unconstrained parameters jointly Gaussian with their own Cholesky factor ``(N, d, d)`` and the
remaining (group-level) sites mean-field: memory and time O(N d^2).

That guide's blocks are independent of the group level, and in a hierarchical model they are not: an
arm's value is ``mu + sigma z`` with ``z`` non-centred, so given the data ``z_i`` moves with the group's
``mu`` and ``sigma``.  A guide that cannot say so pays for it in the ELBO by squeezing the group level
(a spread too small, locations pulled to where the blocks fit), and every arm's interval follows.
`AutoArmCoupledNormal` adds the missing terms: the group level is one full Gaussian (it has few
coordinates), and each arm block given the group level is Gaussian with a mean that moves linearly,
and scales that move log-linearly, with the group-level values of the arm's own group (given a
spread ``sigma``, a well-identified ``z_i`` sits near ``u_i / sigma`` with a width ``~ 1 / sigma``).
Still O(N d (d + C)) with C the coordinates of one group.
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

__all__ = ["AutoArmBlockNormal", "AutoArmCoupledNormal"]


class _BlockCholesky(type(constraints.scaled_unit_lower_cholesky)):
    """NumPyro's ``scaled_unit_lower_cholesky``, mapped by `_SlicedUnitCholesky` (`biject_to` picks the
    transform by the constraint's exact class, so other users of NumPyro's constraint keep NumPyro's)."""


_block_cholesky = _BlockCholesky()


class _SlicedUnitCholesky(dist.transforms.ScaledUnitLowerCholeskyTransform):
    """NumPyro's map of a vector (..., d (d + 1) / 2) to ``(unit lower triangle) * softplus(diagonal)``
    rows, the same numbers, with the triangle laid out by slices and concatenations.  NumPyro writes it
    with two scatters (``vec_to_tril_matrix``, ``add_diag``) whose gradients are gathers: at N = 10^6 arm
    blocks of d = 5 they cost VI's step more than 0.3 s.  Only the forward map differs; the inverse
    (taken once, at the start) is NumPyro's."""

    codomain = _block_cholesky

    def __call__(self, x):
        n = round((np.sqrt(1 + 8 * x.shape[-1]) - 1) / 2)
        below, diag = x[..., :-n], jax.nn.softplus(x[..., -n:])
        batch = x.shape[:-1]
        rows = []
        for i in range(n):  # row i: the i values below the diagonal (NumPy's tril_indices(n, -1) order), 1, zeros
            start = i * (i - 1) // 2
            rows.append(jnp.concatenate([below[..., start:start + i], jnp.ones(batch + (1,), x.dtype),
                                         jnp.zeros(batch + (n - 1 - i,), x.dtype)], axis=-1))
        return jnp.stack(rows, axis=-2) * diag[..., None]


@dist.transforms.biject_to.register(_BlockCholesky)
def _block_cholesky_transform(constraint):
    return _SlicedUnitCholesky()


def _diagonal(matrices):
    """The diagonals (..., d) of (..., d, d) by a mask and a sum, not the gather of ``jnp.diagonal``."""
    return jnp.sum(matrices * np.eye(matrices.shape[-1], dtype=matrices.dtype), axis=-1)


def _flat_order(values: dict, init_locs: dict) -> np.ndarray:
    """``values`` (site -> array shaped like the site's unconstrained value) laid out as NumPyro lays out
    the latent vector: the sites in the order of ``init_locs`` (the model's order), each raveled.  Not
    `jax.tree_util.tree_leaves`, which sorts a dict's keys: with uncertain transitions the model's sites
    (``z``, then ``transitions_*``) are not in sorted order, and the blocks then held coordinates of
    other arms and group-level values (the guides' blocks of the programme study, before this, were)."""
    return np.concatenate([np.ravel(values[name]) for name in init_locs]).astype(np.int64)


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
        owner = _flat_order(owners, self._init_locs)
        in_arm = owner >= 0
        if in_arm.sum() % self.n_arms:
            raise ValueError("the arm sites do not hold the same number of unconstrained values for every arm")
        # block order: arm 0's values, arm 1's, ..., then the global ones; stable, so a site's values keep their order
        self._order = np.concatenate([np.flatnonzero(in_arm)[np.argsort(owner[in_arm], kind="stable")],
                                      np.flatnonzero(~in_arm)])
        self._block_size = int(in_arm.sum() // self.n_arms)
        # the same layout as slices: (start, size, an arm site) per site in the model's order.  An arm site's
        # values of one arm are contiguous (its leading axis is N), so `_order` is a reshape and a
        # concatenation; as a gather and a scatter of N d values it cost more than the model's likelihood
        # (VI's step at N = 10^5 with uncertain transitions) and put an N d index table into every program
        sizes = [int(np.size(value)) for value in self._init_locs.values()]
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(int)
        self._segments = tuple((int(start), size, name in self.arm_sites)
                               for start, size, name in zip(starts, sizes, self._init_locs))

    def _blocks(self, flat):
        """Flat latent (..., L) in the model's order -> (arm blocks (..., N, d), globals (..., G)): the
        values at `_order` (the arm sites' values of each arm, then the others)."""
        batch = flat.shape[:-1]
        arm = [flat[..., start:start + size].reshape(batch + (self.n_arms, size // self.n_arms))
               for start, size, is_arm in self._segments if is_arm]
        other = [flat[..., start:start + size] for start, size, is_arm in self._segments if not is_arm]
        blocks = jnp.concatenate(arm, axis=-1) if arm else jnp.zeros(batch + (self.n_arms, 0), flat.dtype)
        globals_ = jnp.concatenate(other, axis=-1) if other else jnp.zeros(batch + (0,), flat.dtype)
        return blocks, globals_

    def _flat(self, blocks, globals_):
        """Inverse of `_blocks`."""
        batch = jnp.broadcast_shapes(blocks.shape[:-2], globals_.shape[:-1])
        blocks = jnp.broadcast_to(blocks, batch + blocks.shape[-2:])
        globals_ = jnp.broadcast_to(globals_, batch + globals_.shape[-1:])
        pieces, column, offset = [], 0, 0
        for _, size, is_arm in self._segments:
            if is_arm:
                width = size // self.n_arms
                pieces.append(blocks[..., column:column + width].reshape(batch + (size,)))
                column += width
            else:
                pieces.append(globals_[..., offset:offset + size])
                offset += size
        return jnp.concatenate(pieces, axis=-1)

    def _parameters(self):
        init_blocks, init_globals = self._blocks(self._init_latent)
        eye = jnp.broadcast_to(jnp.eye(self._block_size), (self.n_arms, self._block_size, self._block_size))
        return (
            numpyro.param(f"{self.prefix}_block_loc", init_blocks),
            numpyro.param(f"{self.prefix}_block_scale_tril", self._init_scale * eye, constraint=_block_cholesky),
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
        diagonal = _diagonal(self.block_scale_tril)
        total = jnp.sum(jnp.log(jnp.abs(diagonal))) + jnp.sum(jnp.log(self.global_scale))
        return jnp.broadcast_to(total, jnp.shape(x)[:-1])

    def tree_flatten(self):
        raise NotImplementedError("_BlockAffine is built inside the guide, never passed through jit")



# The couplings are stored in units of a tenth, so that Adam's steps on them are a tenth of the others'.
# Their gradients are the noisiest (each one is an arm's score times a group-level deviation): at unit
# scale they wandered and the fit's ELBO came out worse than with no coupling at all (699.5 against
# 694.9 on programme dataset 2, 45 arms); at a tenth, better (689.9).
_COUPLING_UNIT = 0.1


class AutoArmCoupledNormal(AutoArmBlockNormal):
    """The group level ``g`` full-rank Gaussian, each arm block given ``g`` Gaussian with a mean linear
    and scales log-linear in its own group's coordinates of ``g``::

        g ~ N(m, L_g L_g^T),    b_i | g ~ N(loc_i + A_i delta_i, S_i L_i L_i^T S_i),
        delta_i = (g - m)[c(i)],  S_i = diag(exp(B_i delta_i))

    ``c(i)``: the coordinates of the sites in ``group_sites`` (leading axis the group axis) that belong
    to arm i's group, then every other group-level coordinate (shared by all groups).  The arms are
    independent given ``g``, as in the posterior of every built-in model.  With ``A = B = 0`` it is
    `AutoArmBlockNormal` with a full-rank group level; with ``B = 0`` a Gaussian.

    Parameters
    ----------
    model : a NumPyro model
    arm_sites : as for `AutoArmBlockNormal`
    n_arms : N
    groups : (N,) int codes of each arm's group (may be traced), or None: every block coupled to every
        group-level coordinate
    group_sites : names of the group-level sites whose leading axis is the group axis
    init_loc_fn, init_scale : as for NumPyro's autoguides; the couplings start at zero
    """

    def __init__(self, model, *, arm_sites, n_arms, groups=None, group_sites=(), prefix="auto",
                 init_loc_fn=init_to_median, init_scale=0.1):
        self.groups = groups
        self.group_sites = tuple(group_sites)
        super().__init__(model, arm_sites=arm_sites, n_arms=n_arms, prefix=prefix, init_loc_fn=init_loc_fn,
                         init_scale=init_scale)

    def _setup_prototype(self, *args, **kwargs):
        super()._setup_prototype(*args, **kwargs)
        # which group owns each group-level coordinate (-1: shared), in the order of `_blocks`' globals
        owners, n_groups = {}, None
        for name, value in self._init_locs.items():
            shape = np.shape(value)
            if name in self.arm_sites:
                owners[name] = np.full(shape, -2)  # an arm coordinate: dropped below
            elif name in self.group_sites and self.groups is not None and shape:
                if n_groups not in (None, shape[0]):
                    raise ValueError(f"group site {name!r} has {shape[0]} groups on its leading axis, another has {n_groups}")
                n_groups = shape[0]
                owners[name] = np.broadcast_to(np.arange(shape[0]).reshape((-1,) + (1,) * (len(shape) - 1)), shape)
            else:
                owners[name] = np.full(shape, -1)
        owner = _flat_order(owners, self._init_locs)
        owner = owner[self._order][owner[self._order] != -2]  # (G,), the globals' order
        self._n_groups = n_groups or 0
        own = [np.flatnonzero(owner == g) for g in range(self._n_groups)]
        if len({len(o) for o in own}) > 1:
            raise ValueError("the group sites do not hold the same number of unconstrained values for every group")
        self._group_index = np.stack(own) if own else np.zeros((0, 0), np.int64)  # (groups, Cg)
        self._shared_index = np.flatnonzero(owner == -1)  # (Cs,)
        self._n_coupled = self._group_index.shape[1] + self._shared_index.size

    def _coupled(self, deviation):
        """Group-level deviations (..., G) -> each arm's coupled coordinates (..., N, C)."""
        batch = deviation.shape[:-1]
        shared = jnp.broadcast_to(deviation[..., None, self._shared_index],
                                  batch + (self.n_arms, self._shared_index.size))
        if not self._n_groups:
            return shared
        # a one-hot product, not a gather: XLA's CPU gather (and its scatter-add gradient) is slow
        member = jax.nn.one_hot(jnp.asarray(self.groups), self._n_groups, dtype=deviation.dtype)  # (N, groups)
        own = jnp.einsum("ng,...gc->...nc", member, deviation[..., self._group_index])
        return jnp.concatenate([own, shared], axis=-1)

    def _parameters(self):
        init_blocks, init_globals = self._blocks(self._init_latent)
        d, size = self._block_size, init_globals.shape[-1]
        eye = jnp.broadcast_to(jnp.eye(d), (self.n_arms, d, d))
        zeros = jnp.zeros((self.n_arms, d, self._n_coupled), init_blocks.dtype)
        return (
            numpyro.param(f"{self.prefix}_block_loc", init_blocks),
            numpyro.param(f"{self.prefix}_block_scale_tril", self._init_scale * eye, constraint=_block_cholesky),
            numpyro.param(f"{self.prefix}_block_loc_coupling", zeros),
            numpyro.param(f"{self.prefix}_block_scale_coupling", zeros),
            numpyro.param(f"{self.prefix}_global_loc", init_globals),
            numpyro.param(f"{self.prefix}_global_scale_tril", self._init_scale * jnp.eye(size, dtype=init_globals.dtype),
                          constraint=constraints.scaled_unit_lower_cholesky),
        )

    def _posterior(self, *values):
        base = dist.Normal(jnp.zeros(self.latent_dim), 1.0).to_event(1)
        return dist.TransformedDistribution(base, _CoupledAffine(self, *values))

    def _values(self, params):
        return tuple(params[f"{self.prefix}_{name}"] for name in
                     ("block_loc", "block_scale_tril", "block_loc_coupling", "block_scale_coupling", "global_loc",
                      "global_scale_tril"))

    def get_transform(self, params):
        return _CoupledAffine(self, *self._values(params))

    def median(self, params):
        values = self._values(params)
        return self._unpack_and_constrain(self._flat(values[0], values[4]), params)

    def _conditional(self, block_loc, loc_coupling, scale_coupling, global_loc, globals_):
        """Each block's mean (..., N, d) and log row scales (..., N, d) given group-level values (..., G)."""
        loc_coupling, scale_coupling = _COUPLING_UNIT * loc_coupling, _COUPLING_UNIT * scale_coupling
        coupled = self._coupled(globals_ - global_loc)
        return (block_loc + jnp.einsum("ndc,...nc->...nd", loc_coupling, coupled),
                jnp.einsum("ndc,...nc->...nd", scale_coupling, coupled))

    def arm_conditionals(self, params, globals_):
        """Each arm block's Gaussian given the group-level values (..., G): (loc (..., N, d), scale_tril
        (..., N, d, d))."""
        block_loc, block_scale_tril, loc_coupling, scale_coupling, global_loc, _ = self._values(params)
        loc, log_scale = self._conditional(block_loc, loc_coupling, scale_coupling, global_loc, globals_)
        return loc, jnp.exp(log_scale)[..., None] * block_scale_tril

    def global_log_density(self, params, globals_):
        *_, global_loc, global_scale_tril = self._values(params)
        if not global_loc.shape[-1]:
            return jnp.zeros(globals_.shape[:-1], globals_.dtype)
        return dist.MultivariateNormal(global_loc, scale_tril=global_scale_tril).log_prob(globals_)


class _CoupledAffine(Transform):
    """Standard normals (L,) -> the latent vector: ``g = m + L_g eps_g``, then each block
    ``loc_i(g) + S_i(g) L_i eps_i``.  Triangular (g first), so the log-determinant is the diagonals'
    plus the log row scales."""

    domain = constraints.real_vector
    codomain = constraints.real_vector

    def __init__(self, guide, block_loc, block_scale_tril, loc_coupling, scale_coupling, global_loc, global_scale_tril):
        self.guide = guide
        self.block_loc, self.block_scale_tril = block_loc, block_scale_tril
        self.loc_coupling, self.scale_coupling = loc_coupling, scale_coupling
        self.global_loc, self.global_scale_tril = global_loc, global_scale_tril

    def _conditional(self, globals_):
        return self.guide._conditional(self.block_loc, self.loc_coupling, self.scale_coupling, self.global_loc, globals_)

    def __call__(self, x):
        blocks, globals_ = self.guide._blocks(x)
        globals_ = self.global_loc + jnp.einsum("ij,...j->...i", self.global_scale_tril, globals_)
        loc, log_scale = self._conditional(globals_)
        blocks = loc + jnp.exp(log_scale) * jnp.einsum("nij,...nj->...ni", self.block_scale_tril, blocks)
        return self.guide._flat(blocks, globals_)

    def _inverse(self, y):
        blocks, globals_ = self.guide._blocks(y)
        centred = (globals_ - self.global_loc)[..., None]
        tril = jnp.broadcast_to(self.global_scale_tril, centred.shape[:-2] + self.global_scale_tril.shape)
        standard_globals = jax.scipy.linalg.solve_triangular(tril, centred, lower=True)[..., 0]
        loc, log_scale = self._conditional(globals_)
        centred = ((blocks - loc) * jnp.exp(-log_scale))[..., None]
        tril = jnp.broadcast_to(self.block_scale_tril, centred.shape[:-1] + centred.shape[-2:-1])
        standard = jax.scipy.linalg.solve_triangular(tril, centred, lower=True)[..., 0]
        return self.guide._flat(standard, standard_globals)

    def log_abs_det_jacobian(self, x, y, intermediates=None):
        diagonals = (_diagonal(self.block_scale_tril), jnp.diagonal(self.global_scale_tril))
        constant = sum(jnp.sum(jnp.log(jnp.abs(diagonal))) for diagonal in diagonals)
        _, log_scale = self._conditional(self.guide._blocks(y)[1])
        return constant + jnp.sum(log_scale, axis=(-2, -1))

    def tree_flatten(self):
        raise NotImplementedError("_CoupledAffine is built inside the guide, never passed through jit")
