"""Train state, optimizer, and the pure training / validation steps.

Every function here works on ONE seed; seed-parallel runs ``jax.vmap`` them over a leading seed
axis S of the state and the batch (see ``loop.py``), so S seeds cost one compiled program.

  tx = make_optimizer(config, trainable, params)
  state = create_train_state(pdef, tx, seed, example_batch, flat=uses_flat_params(config))
  state, metrics = train_step(state, batch)          # batch: raw values, normalised inside
  metrics = eval_step(state, batch)                  # deterministic (no dropout)
  state = update_best(state, val_loss)               # best-validation parameters, on device
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import ml_collections
import optax

from wavelet_jax import losses
from wavelet_jax.data.stats import NormStats
from wavelet_jax.train.flat import FlatLayout, FlatParams, adamw_from_config, as_tree, make_flat_optimizer
from wavelet_jax.train.policies import PolicyDef

__all__ = ["TrainState", "uses_flat_params", "make_optimizer", "create_train_state", "make_train_step", "make_eval_step", "update_best"]


@flax.struct.dataclass
class TrainState:
    """Everything a run needs to continue bit-identically (checkpointed as one pytree).

    ``rng`` is a raw uint32[2] key: the dropout key of step t is ``fold_in(rng, t)``, so a resumed
    run draws exactly the keys an uninterrupted one would. ``consts`` holds frozen collections and
    the WPA reference theta_bg^(0). ``best_*`` track the best validation loss and its parameters.
    ``params`` and ``best_params`` are the parameter tree, or, with ``config.flat_params``
    (``uses_flat_params``), ``FlatParams`` (one float32 vector; ``.tree()`` gives the tree) with
    the optimiser's state over that vector; ``as_tree`` reads both.
    """

    step: jax.Array  # int32 []
    params: Any  # FlatParams, or the parameter tree
    opt_state: Any
    consts: Any
    rng: jax.Array  # uint32 [2]
    best_params: Any  # as params
    best_val: jax.Array  # float32 [] (inf before the first validation)
    best_step: jax.Array  # int32 [] (-1 before the first validation)


def uses_flat_params(config: ml_collections.ConfigDict) -> bool:
    """Whether a run's state holds its parameters as one flat vector (``FlatParams``):
    ``config.flat_params`` (off by default; not with ``seed_axis="map"``, whose seeds read their
    parameters as separate leaves, as a one-seed run does, to stay bit for bit their single-seed
    runs: read out of one vector, XLA's CPU kernels round a few reductions differently for one seed
    than for several)."""
    return bool(config.get("flat_params", False))


def make_optimizer(config: ml_collections.ConfigDict, trainable, params) -> optax.GradientTransformation:
    """AdamW (paper: lr 1e-4, weight decay 1e-4) with optional warm-up, cosine decay and clipping;
    parameters marked False in ``trainable`` (frozen BatchNorm, attention key biases) get exactly
    zero updates. On the flat parameter vector (``wavelet_jax.train.flat``) of ``params`` (arrays or
    ``jax.ShapeDtypeStruct``: only the layout is used) where ``uses_flat_params(config)``, else on
    the tree."""
    if uses_flat_params(config):
        return make_flat_optimizer(config, FlatLayout.of(params), trainable)
    tx = adamw_from_config(config)
    labels = jax.tree.map(lambda t: "train" if t else "frozen", trainable)
    # optax.flatten runs the update on one concatenated vector: the same arithmetic per element,
    # far fewer kernels to compile (one per transformation instead of one per parameter leaf).
    return optax.multi_transform({"train": optax.flatten(tx), "frozen": optax.set_to_zero()}, labels)


def create_train_state(
    pdef: PolicyDef, tx: optax.GradientTransformation, seed, example_batch, variables=None, flat: bool = False
) -> TrainState:
    """A fresh state of one seed (an int, or a traced int32 scalar under jit).

    Parameters are initialised from an ``rbg`` key (XLA compiles its generator far faster than
    threefry's, which matters for the first run on a CPU); the dropout root key is a threefry key,
    whose draws are the same whether or not the step is vmapped over seeds. ``variables`` (e.g. with
    imported ImageNet weights) replaces the random initialisation. ``flat``: the parameters as
    ``FlatParams`` (``uses_flat_params(config)``; ``tx`` made by ``make_optimizer`` for the same config).
    """
    if variables is None:
        variables = pdef.init(jax.random.key(seed, impl="rbg"), example_batch)
    params = FlatParams.of(variables["params"]) if flat else variables["params"]
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        opt_state=tx.init(params.flat if flat else params),
        consts=pdef.consts(variables),
        rng=jax.random.key_data(jax.random.fold_in(jax.random.key(seed), 1)),
        # A distinct buffer: ``params`` is donated to the train step while ``best_params`` lives on.
        best_params=jax.tree.map(jnp.copy, params),
        best_val=jnp.full((), jnp.inf, jnp.float32),
        best_step=jnp.full((), -1, jnp.int32),
    )


def normalize_batch(stats: NormStats, batch) -> dict:
    out = dict(batch)
    out["qpos"] = stats.normalize_qpos(batch["qpos"])
    out["actions"] = stats.normalize_actions(batch["actions"])
    return out


def flat_norm(tree) -> jax.Array:
    """The L2 norm of all of ``tree``'s leaves together, as ``optax.global_norm`` but over one
    concatenated vector: one reduction instead of one per leaf (a GPU kernel each, the parameter
    tree has hundreds of leaves); the same value to float32 rounding (the sums run in another order)."""
    return jnp.sqrt(jnp.sum(jnp.square(losses.flatten_leaves(tree))))


def make_train_step(
    pdef: PolicyDef, tx: optax.GradientTransformation, stats: NormStats, nan_at_step: int = -1
) -> Callable:
    """``train_step(state, batch) -> (state, metrics)`` for one seed (pure; jit/vmap it).

    ``nan_at_step`` >= 0 poisons the loss at that step: a fault-injection hook used by the tests
    of the non-finite-loss guard.
    """

    def train_step(state: TrainState, batch):
        key = jax.random.fold_in(jax.random.wrap_key_data(state.rng), state.step)
        nb = normalize_batch(stats, batch)

        flat = isinstance(state.params, FlatParams)
        as_params = state.params.layout.unflatten if flat else (lambda p: p)

        def loss_fn(p):
            loss, metrics = pdef.loss(as_params(p), state.consts, nb, key, train=True)
            if nan_at_step >= 0:
                loss = jnp.where(state.step == nan_at_step, jnp.nan, loss)
            return loss, metrics

        # Flat: the gradient is one vector (the transpose of the layout's split), updated in one pass.
        p = state.params.flat if flat else state.params
        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(p)
        updates, opt_state = tx.update(grads, state.opt_state, p)
        params = state.params.replace(flat=p + updates) if flat else optax.apply_updates(p, updates)
        metrics = dict(metrics, loss=loss, grad_norm=flat_norm(grads))
        return state.replace(step=state.step + 1, params=params, opt_state=opt_state), metrics

    return train_step


def make_eval_step(pdef: PolicyDef, stats: NormStats) -> Callable:
    """``eval_step(state, batch) -> {"l1_sum", "count"}``: deterministic L1 of the current params."""

    def eval_step(state: TrainState, batch):
        nb = normalize_batch(stats, batch)
        _, metrics = pdef.loss(as_tree(state.params), state.consts, nb, jax.random.key(0), train=False)
        n = jnp.asarray(batch["qpos"].shape[0], jnp.float32)
        return {"l1_sum": metrics["l1"] * n, "count": n}

    return eval_step


def update_best(state: TrainState, val_loss: jax.Array) -> TrainState:
    """Keeps the parameters of the lowest validation loss so far (ties keep the earlier step)."""
    better = val_loss < state.best_val
    pick = lambda new, old: jnp.where(better, new, old)  # noqa: E731
    return state.replace(
        best_params=jax.tree.map(pick, state.params, state.best_params),
        best_val=jnp.where(better, val_loss, state.best_val),
        best_step=jnp.where(better, state.step, state.best_step),
    )
