"""MJX's constraint-solver loop with a fixed trip count, so a GPU need not wait on its condition.

MJX's Newton solver (``mujoco.mjx._src.solver.solve``) iterates in a ``jax.lax.while_loop`` that ends
when ``solver_niter >= opt.iterations`` or the improvement or gradient falls under ``opt.tolerance``.
XLA runs a while loop whose trip count it cannot prove on a GPU by copying the condition to the host
after every iteration and blocking the host until the device has finished it: with 10 substeps per
control step and up to 6 Newton iterations each, that is up to 60 host-device round trips per
control step, each one draining the stream, so the host cannot queue work ahead of the device. A
loop of known trip count is queued iteration after iteration with no wait (XLA's ``WhileThunk``
with a trip count).

``fixed_trip_loop(trips)`` swaps, while MJX's step is traced, the solver module's ``jax`` for a view
of it whose ``lax.while_loop`` runs exactly ``trips`` iterations: iteration i evaluates the
condition on the current value and keeps the body's result only where it holds. The solver's
condition is false from ``opt.iterations`` iterations on, and once false it stays false (the value
no longer changes), so with ``trips = opt.iterations`` the result is that of the while loop. Under
``vmap`` (a batch of envs) JAX's own batched while loop already runs the body for every env and
selects by each env's condition until all are done, so the fixed loop computes the same thing,
with at most a few more masked iterations (``tests/envs/test_solver_loop.py`` checks that the two
agree). The price is those extra iterations: the while loop stops once every env of the batch has
converged, often before ``opt.iterations``. On the 2-core CPU (64 Insertion envs, physics only,
both under the same background load) the fixed loop ran 30.1 control steps/s against 42.7 for the
while loop (``bench/results/sim_throughput_cpu_loop_{fixed,while}.json``), and on one H100 both
fixed-loop variants measured (with XLA's command buffers, unrolled or library linear algebra) were
slower than the default too (``docs/benchmarks.md``): the saved round trips do not
outweigh the extra iterations (``bench/solver_iterations.py`` counts them), so the fixed loop is
opt-in.

``WAVELET_JAX_SOLVER_LOOP`` chooses: ``while`` (the default: MJX's own loop) or ``fixed``. It is
read each time an env's step is traced.
"""

from __future__ import annotations

import contextlib
import os

import jax
import jax.numpy as jnp
from mujoco.mjx._src import solver as _mjx_solver

ENV_VAR = "WAVELET_JAX_SOLVER_LOOP"
CHOICES = ("while", "fixed")


def choice_from_env() -> str:
    """``WAVELET_JAX_SOLVER_LOOP`` (unset or empty means ``while``), checked."""
    choice = os.environ.get(ENV_VAR, "") or "while"
    if choice not in CHOICES:
        raise ValueError(f"{ENV_VAR}={choice!r} is not one of {CHOICES}")
    return choice


def fixed_trip_while_loop(trips: int, count=None):
    """A ``jax.lax.while_loop`` replacement that runs ``trips`` masked iterations (a ``lax.scan``).

    ``count``, if given, is called on the host (``jax.debug.callback``) after each loop with the
    number of iterations whose condition held, the trips MJX's own loop would have made (capped at
    ``trips``). Under ``vmap`` it is called once per batch element, in batch order.
    """
    if int(trips) < 1:
        raise ValueError(f"fixed_trip_while_loop: trips must be >= 1, got {trips}")

    def while_loop(cond_fun, body_fun, init_val):
        def masked(val):  # one iteration, kept only where the condition holds
            go = cond_fun(val)
            return go, jax.tree.map(lambda a, b: jnp.where(go, a, b), body_fun(val), val)

        if count is None:  # the plain loop carries nothing but the value
            return jax.lax.scan(lambda val, _: (masked(val)[1], None), init_val, None, length=int(trips))[0]

        def counted(carry, _):
            go, val = masked(carry[0])
            return (val, carry[1] + go.astype(jnp.int32)), None

        val, n = jax.lax.scan(counted, (init_val, jnp.int32(0)), None, length=int(trips))[0]
        jax.debug.callback(count, n)
        return val

    return while_loop


class _LaxView:
    def __init__(self, while_loop):
        self.while_loop = while_loop

    def __getattr__(self, name):
        return getattr(jax.lax, name)


class _JaxView:
    def __init__(self, while_loop):
        self.lax = _LaxView(while_loop)

    def __getattr__(self, name):
        return getattr(jax, name)


@contextlib.contextmanager
def fixed_trip_loop(trips: int, count=None):
    """Within the block, MJX's solver loop (traced there) runs exactly ``trips`` iterations
    (``count``: see ``fixed_trip_while_loop``)."""
    if getattr(_mjx_solver, "jax", None) is not jax:
        raise RuntimeError(
            "envs.solver_loop: mujoco.mjx._src.solver no longer refers to jax as expected; set "
            f"{ENV_VAR}=while"
        )
    _mjx_solver.jax = _JaxView(fixed_trip_while_loop(trips, count))
    try:
        yield
    finally:
        _mjx_solver.jax = jax


def loop_context(iterations: int, choice: str | None = None):
    """The context to trace MJX's step in (``choice``, else ``WAVELET_JAX_SOLVER_LOOP``): a fixed
    loop of ``iterations`` trips, or nothing."""
    choice = choice_from_env() if choice is None else choice
    if choice not in CHOICES:
        raise ValueError(f"solver loop {choice!r} is not one of {CHOICES}")
    return fixed_trip_loop(iterations) if choice == "fixed" else contextlib.nullcontext()
