"""Train state, optimizer, and the pure training / validation steps, each of ONE seed: a run
``jax.vmap``s them over a leading seed axis of the state and the batch (``sharding.over_seeds``).
Batches hold raw values (normalised inside the steps); the validation step is deterministic.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import ml_collections
import optax

from wavelet_jax.data.stats import NormStats
from wavelet_jax.flat import FlatLayout, FlatParams
from wavelet_jax.policies import PolicyDef

__all__ = ["TrainState", "adamw_from_config", "make_optimizer", "create_train_state", "normalize_batch",
           "make_train_step", "with_metrics_ring", "metrics_ring", "make_eval_step", "update_best", "host_device"]


@flax.struct.dataclass
class TrainState:
    """Everything a run needs to continue bit-identically (checkpointed as one pytree).

    The dropout key of step t is ``fold_in(rng, t)``; ``consts`` holds frozen collections and the WPA
    reference theta_bg^(0); ``params`` / ``best_params`` are ``FlatParams`` (the optimiser's state is
    over the vector); ``best_*`` track the best validation loss.
    """

    step: jax.Array  # int32 []
    params: FlatParams
    opt_state: Any
    consts: Any
    rng: jax.Array  # uint32 [2]
    best_params: FlatParams
    best_val: jax.Array  # float32 [] (inf before the first validation)
    best_step: jax.Array  # int32 [] (-1 before the first validation)


def adamw_from_config(config: ml_collections.ConfigDict) -> optax.GradientTransformation:
    """The config's AdamW (paper: lr 1e-4, weight decay 1e-4) with its warm-up and cosine decay,
    after the global-norm clip of ``optim.grad_clip`` (0: none)."""
    o = config.optim
    steps, warmup = int(config.num_steps), int(o.warmup_steps)
    if o.schedule == "cosine":
        lr = optax.warmup_cosine_decay_schedule(0.0, o.lr, max(warmup, 1), max(steps, warmup + 1), o.lr * o.final_lr_ratio)
    elif warmup > 0:
        lr = optax.join_schedules([optax.linear_schedule(0.0, o.lr, warmup), optax.constant_schedule(o.lr)], [warmup])
    else:
        lr = o.lr
    adamw = optax.adamw(lr, b1=o.b1, b2=o.b2, eps=o.eps, weight_decay=o.weight_decay)
    clip = float(o.grad_clip or 0.0)
    return optax.chain(optax.clip_by_global_norm(clip), adamw) if clip > 0 else adamw


def _in_segments(n: int, segments) -> jax.Array:
    """bool[n]: True inside any of ``segments`` (an iota compare per run; no constant of n values)."""
    idx = jax.lax.iota(jnp.int32, n)
    inside = jnp.zeros((n,), bool)
    for a, b in segments:
        inside = inside | ((idx >= a) & (idx < b))
    return inside


def make_optimizer(config: ml_collections.ConfigDict, trainable, params) -> optax.GradientTransformation:
    """AdamW (``adamw_from_config``) on the flat vector of ``params`` (arrays or shapes: only the
    layout is used). Leaves marked False in ``trainable`` get exactly zero updates: their gradient
    entries are zeroed before AdamW (no effect on the clip norm or moments), their updates after."""
    tx = adamw_from_config(config)
    layout = FlatLayout.of(params)
    frozen = layout.segments(trainable)
    if not frozen:
        return tx

    def update(grads, state, params=None):
        keep = ~_in_segments(layout.size, frozen)
        updates, state = tx.update(jnp.where(keep, grads, 0.0), state, params)
        return jnp.where(keep, updates, 0.0), state

    return optax.GradientTransformation(tx.init, update)


def host_device():
    """The CPU device initial states are made on (a GPU would first compile the init program, the
    model's forward pass with its convolutions autotuned, for minutes); None where JAX runs without
    its CPU backend (``JAX_PLATFORMS``), so that the default device does it."""
    try:
        return jax.devices("cpu")[0]
    except RuntimeError:
        return None


def create_train_state(pdef: PolicyDef, tx: optax.GradientTransformation, seed, example_batch, variables=None) -> TrainState:
    """A fresh state of one seed (an int, or a traced int32 scalar under jit): parameters from an ``rbg``
    key (or ``variables``), the dropout root a threefry key (the same draws vmapped or not)."""
    if variables is None:
        variables = pdef.init(jax.random.key(seed, impl="rbg"), example_batch)
    params = FlatParams.of(variables["params"])
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        opt_state=tx.init(params.flat),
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


def make_train_step(pdef: PolicyDef, tx: optax.GradientTransformation, stats: NormStats) -> Callable:
    """``train_step(state, batch) -> (state, metrics)`` for one seed (pure; jit/vmap it)."""

    def train_step(state: TrainState, batch):
        key = jax.random.fold_in(jax.random.wrap_key_data(state.rng), state.step)
        nb = normalize_batch(stats, batch)

        def loss_fn(flat):
            return pdef.loss(state.params.layout.unflatten(flat), state.consts, nb, key, train=True)

        # The gradient is one vector (the transpose of the layout's split), updated in one pass.
        p = state.params.flat
        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(p)
        updates, opt_state = tx.update(grads, state.opt_state, p)
        metrics = dict(metrics, loss=loss, grad_norm=jnp.sqrt(jnp.sum(jnp.square(grads))))
        return state.replace(step=state.step + 1, params=state.params.replace(flat=p + updates), opt_state=opt_state), metrics

    return train_step


def with_metrics_ring(step: Callable, size: int) -> Callable:
    """``step(state, *args) -> (state, metrics)`` as ``(state, ring, *args) -> (state, ring)``: the
    metrics of the step reaching ``state.step`` n go to row ``(n - 1) % size`` of ``ring``. Donated,
    every output reuses an input buffer, so XLA's GPU runtime replays the CUDA graphs unchanged."""

    def ringed(state, ring, *args):
        state, metrics = step(state, *args)
        slot = (jnp.ravel(state.step)[0] - 1) % size
        return state, jax.tree.map(lambda r, m: jax.lax.dynamic_update_index_in_dim(r, m, slot, 0), ring, metrics)

    return ringed


def metrics_ring(step: Callable, size: int, *args) -> dict:
    """Zeros ``[size, ...]`` for each metric of ``step(*args)`` (shapes only; nothing runs)."""
    shapes = jax.eval_shape(step, *args)[1]
    return jax.tree.map(lambda s: jnp.zeros((size,) + s.shape, s.dtype), shapes)


def make_eval_step(pdef: PolicyDef, stats: NormStats) -> Callable:
    """``eval_step(state, batch) -> {"l1_sum", "count"}``: deterministic L1 of the current params."""

    def eval_step(state: TrainState, batch):
        nb = normalize_batch(stats, batch)
        _, metrics = pdef.loss(state.params.tree(), state.consts, nb, jax.random.key(0), train=False)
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
