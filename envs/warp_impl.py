"""MJX's Warp implementation of the physics (``envs.make(task, impl="warp")``), for NVIDIA GPUs.

Needs ``warp-lang`` (docs/envs.md). All environments of a vmapped batch share one contact buffer of
``naconmax`` slots (``max_worlds`` times the JAX implementation's per-environment capacity); each
contact carries its environment (``contact__worldid``) and only the first ``nacon`` slots are filled,
in no fixed order. :func:`world_any` turns it into per-environment flags (a maximum over contacts,
so order-free): inside ``jax.vmap`` through a custom batching rule, outside as one environment's.
One level of ``jax.vmap`` only; on a GPU not bit-reproducible, so datasets use ``impl="jax"``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

IMPLS = ("jax", "warp")


def check_impl(impl: str) -> str:
    """`impl` if it is one of IMPLS and can run here; else a ValueError / RuntimeError that says why."""
    if impl not in IMPLS:
        raise ValueError(f"impl={impl!r}: unknown physics implementation; expected one of {IMPLS}")
    if impl == "warp":
        try:
            from mujoco.mjx import warp as mjx_warp  # noqa: F401  (MJX's Warp bindings)

            installed = bool(mjx_warp.WARP_INSTALLED)
        except ImportError:
            installed = False
        if installed:
            import warp

            warp.config.log_level = warp.LOG_WARNING  # no line per kernel module loaded
        if not installed:
            raise RuntimeError(
                "impl='warp' needs the package warp-lang (pip install -e '.[warp]'), which is not "
                "importable here; impl='jax' (the default) does not."
            )
    return impl


def quiet_iteration_limits(mjx_model):
    """`mjx_model` (impl="warp") without Warp's printed warning for each step whose solver or line
    search used all of its iterations: the JAX physics stops there silently too, and the tuned scene
    does so by design (``scene.Physics.iterations``). Warp's other overflow warnings (constraint rows,
    contacts, NaN accelerations) stay on."""
    from mujoco.mjx.third_party.mujoco_warp import OverflowType

    limits = int(OverflowType.ITERATIONS | OverflowType.LS_ITERATIONS)
    warn = int(mjx_model.opt._impl.warn_overflow)
    return mjx_model.tree_replace({"opt._impl.warn_overflow": warn & ~limits})


@functools.lru_cache(maxsize=None)
def _world_any_fn(size: int):
    @jax.custom_batching.custom_vmap
    def world_any(marker, keys, values, worldid):
        del marker
        return jnp.zeros(size, bool).at[keys].max(values & (worldid == 0), mode="drop")

    @world_any.def_vmap
    def _rule(axis_size, in_batched, marker, keys, values, worldid):
        del marker
        if any(in_batched[1:]):
            raise NotImplementedError(
                "envs.warp_impl.world_any: the contact buffer is batched, i.e. the environments are "
                "vmapped more than once; impl='warp' supports one jax.vmap over environments"
            )
        ok = values & (worldid >= 0) & (worldid < axis_size)
        out = jnp.zeros((axis_size, size), bool).at[jnp.clip(worldid, 0, axis_size - 1), keys].max(ok, mode="drop")
        return out, True

    return world_any


def world_any(marker: jax.Array, keys: jax.Array, values: jax.Array, worldid: jax.Array, size: int) -> jax.Array:
    """bool [size] for this environment: out[k] = any(values[i] for its contacts i with keys[i] == k).

    Args:
      marker: any array of this environment's data (e.g. ``data.qpos``); it tells the batching rule
        how many environments the batch holds.
      keys: int [naconmax] in [0, size); values: bool [naconmax] (False for unfilled slots);
      worldid: int [naconmax], each contact's environment in the batch.
    """
    return _world_any_fn(int(size))(marker, keys, values, worldid)


def contacts(data):
    """(geom1, geom2, dist, any_by) of this environment's contacts in a Warp data's shared buffer.

    geom1, geom2, dist: [naconmax], with dist = inf in the unfilled slots; any_by(keys, values, size)
    -> bool [size]: whether any of this environment's contacts i with keys[i] == k has values[i]
    (keys and values per slot, or per slot repeated: [r * naconmax]).
    """
    imp = data._impl
    geom, world = imp.contact__geom, imp.contact__worldid
    filled = jnp.arange(geom.shape[0]) < imp.nacon.reshape(-1)[0]
    dist = jnp.where(filled, imp.contact__dist, jnp.inf)

    def any_by(keys, values, size):
        return world_any(data.qpos, keys, values, jnp.tile(world, keys.shape[0] // world.shape[0]), size)

    return geom[:, 0], geom[:, 1], dist, any_by
