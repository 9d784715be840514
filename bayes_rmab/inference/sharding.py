"""The arm axis on a device mesh, with JAX's own sharding.

Arms are independent given the rewards except through the soft top-k threshold, a sum over arms, so
splitting the arm axis over devices needs no scheme of our own: the data and the per-arm parameters
are placed with a `jax.sharding.NamedSharding` over a one-axis mesh named ``"arm"``, and the compiled
programs (the same ones as on one device) run partitioned by XLA, which turns the threshold's sums
into cross-device reductions.

`fit` does this itself (``shard_arms=None``: whenever more than one device is present); the functions
here are for users of the lower-level API (`expert_data` + `log_likelihood`).

Several processes (`jax.distributed.initialize`, one per host or several on one machine): the mesh
spans every process's devices, each process places only its own arms, and a result split over them
is read through `to_host`, which gathers it, so that every process holds the whole of it.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from bayes_rmab.core.likelihood import ExpertData

__all__ = ["ARM_AXIS", "arm_mesh", "shard_along_arms", "shard_expert_data", "shard_leading_arms", "shard_inputs",
           "to_host"]

ARM_AXIS = "arm"


def arm_mesh(n_arms: int, devices=None) -> Mesh | None:
    """A one-axis mesh over as many of ``devices`` (default: all, across hosts) as divide ``n_arms``.

    Returns None when that is a single device: then nothing is sharded and the code path is the
    single-device one.
    """
    devices = list(jax.devices() if devices is None else devices)
    count = next(d for d in range(len(devices), 0, -1) if n_arms % d == 0)
    if count == 1:
        return None
    return Mesh(np.array(devices[:count]), (ARM_AXIS,))


def shard_along_arms(array, mesh: Mesh | None, axis: int = 0):
    """Place ``array`` on ``mesh`` split along ``axis`` (its arm axis); unchanged when ``mesh`` is None.

    Built shard by shard (`jax.make_array_from_callback`), so on several hosts each host only
    transfers its own arms (every host must hold the same full array).
    """
    if mesh is None or array is None:
        return array
    axis = axis % np.ndim(array)
    sharding = NamedSharding(mesh, PartitionSpec(*([None] * axis + [ARM_AXIS])))
    if isinstance(array, jax.Array):
        return jax.device_put(array, sharding)
    array = np.asarray(array)
    return jax.make_array_from_callback(array.shape, sharding, lambda index: array[index])


def shard_expert_data(data: ExpertData, mesh: Mesh | None) -> ExpertData:
    """`ExpertData` with transitions, index tables, states and actions split along the arm axis."""
    if mesh is None:
        return data
    return dataclasses.replace(
        data,
        transitions=shard_along_arms(data.transitions, mesh, 0),
        tables=shard_along_arms(data.tables, mesh, 0),
        states=shard_along_arms(data.states, mesh, -1),
        actions=shard_along_arms(data.actions, mesh, -1),
        observed=None if data.observed is None else shard_along_arms(data.observed, mesh, -1),
    )


def shard_leading_arms(tree, mesh: Mesh | None, n_arms: int):
    """Split every array leaf whose leading axis has length ``n_arms`` (per-arm parameters, optimiser
    moments, groups, features); other leaves are replicated on the mesh."""
    if mesh is None:
        return tree
    replicated = NamedSharding(mesh, PartitionSpec())

    def place(leaf):
        if not hasattr(leaf, "shape") or getattr(leaf, "dtype", None) is None or jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            return leaf
        if leaf.ndim >= 1 and leaf.shape[0] == n_arms:
            return shard_along_arms(leaf, mesh, 0)
        return jax.device_put(leaf, replicated)

    return jax.tree_util.tree_map(place, tree)


def shard_inputs(data: ExpertData, tree, mesh: Mesh | None):
    """A fit's inputs on the mesh: the data (`shard_expert_data`) and a tree of per-arm or shared
    values such as the context and the start (`shard_leading_arms`); unchanged without a mesh."""
    return shard_expert_data(data, mesh), shard_leading_arms(tree, mesh, data.shape[-1])


def to_host(tree):
    """Every array of ``tree`` as a NumPy array, whole on every process (`jax.device_get` otherwise).

    On several processes an array split over devices that are not all this process's cannot be
    read here (``np.asarray`` raises); it is gathered first
    (`jax.experimental.multihost_utils.process_allgather`).  That is a collective: every process
    must call `to_host` on the same tree at the same point, as they do when they run the same fit.
    Replicated arrays are read from this process's own copy.
    """

    def whole(leaf):
        if isinstance(leaf, jax.Array) and not (leaf.is_fully_addressable or leaf.is_fully_replicated):
            return np.asarray(multihost_utils.process_allgather(leaf, tiled=True))
        return jax.device_get(leaf)

    return jax.tree_util.tree_map(whole, tree)
