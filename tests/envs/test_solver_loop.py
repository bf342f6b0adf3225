"""envs/solver_loop.py: the fixed-trip replacement of MJX's solver loop computes what the while loop
does (a toy loop, then a batch of envs stepped both ways), and the switch's choices."""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import mujoco
import pytest
from mujoco import mjx
from mujoco.mjx._src import solver as mjx_solver

import envs
from envs import solver_loop


def _toy(limit):
    # Halve x until it is under `limit` or 5 steps were taken: elements stop at different steps.
    def cond(c):
        x, n = c
        return (x >= limit) & (n < 5)

    def body(c):
        x, n = c
        return x * 0.5, n + 1

    return cond, body


@pytest.mark.parametrize("batched", [False, True])
def test_fixed_trip_loop_equals_the_while_loop(batched):
    x0 = jnp.asarray([0.3, 1.0, 3.0, 17.0, 1e6], jnp.float32)
    n0 = jnp.zeros(5, jnp.int32)

    def run(loop, x, n):
        cond, body = _toy(1.0)
        return loop(cond, body, (x, n))

    fixed = solver_loop.fixed_trip_while_loop(5)
    if batched:
        want = jax.vmap(lambda x, n: run(jax.lax.while_loop, x, n))(x0, n0)
        got = jax.jit(jax.vmap(lambda x, n: run(fixed, x, n)))(x0, n0)
    else:
        want = [run(jax.lax.while_loop, x, n) for x, n in zip(x0, n0)]
        want = tuple(jnp.stack(v) for v in zip(*want))
        got = tuple(jnp.stack(v) for v in zip(*[run(fixed, x, n) for x, n in zip(x0, n0)]))
    np.testing.assert_array_equal(np.asarray(got[0]), np.asarray(want[0]))
    np.testing.assert_array_equal(np.asarray(got[1]), np.asarray(want[1]))
    assert list(np.asarray(got[1])) == [0, 1, 2, 5, 5]  # the loop really stopped at different steps


def test_the_counter_reports_each_elements_trips_in_batch_order():
    seen = []
    fixed = solver_loop.fixed_trip_while_loop(5, count=lambda n: seen.append(int(n)))
    cond, body = _toy(1.0)
    x0 = jnp.asarray([0.3, 1.0, 3.0, 17.0, 1e6], jnp.float32)

    def twice(x):  # two loops in a row inside the batched program, the second from 4x the first's end
        x, _ = fixed(cond, body, (x, jnp.int32(0)))
        return fixed(cond, body, (x * 4.0, jnp.int32(0)))

    jax.block_until_ready(jax.jit(jax.vmap(twice))(x0))
    # The while loop's trips (capped at 5), element by element, loop after loop.
    assert seen == [0, 1, 2, 5, 5] + [1, 2, 2, 2, 5]


def test_too_few_trips_truncate_so_the_count_matters():
    cond, body = _toy(1.0)
    x, n = solver_loop.fixed_trip_while_loop(2)(cond, body, (jnp.float32(17.0), jnp.int32(0)))
    assert int(n) == 2 and float(x) == 17.0 / 4
    with pytest.raises(ValueError, match="trips must be >= 1"):
        solver_loop.fixed_trip_while_loop(0)


def test_choices(monkeypatch):
    assert isinstance(solver_loop.loop_context(6, "while"), contextlib.nullcontext)
    with pytest.raises(ValueError, match="'sometimes' is not one of"):
        solver_loop.loop_context(6, "sometimes")
    monkeypatch.setenv(solver_loop.ENV_VAR, "sometimes")
    with pytest.raises(ValueError, match="WAVELET_JAX_SOLVER_LOOP='sometimes'"):
        solver_loop.loop_context(6)
    monkeypatch.setenv(solver_loop.ENV_VAR, "")
    assert solver_loop.choice_from_env() == "while"
    with solver_loop.loop_context(6, "fixed"):
        assert mjx_solver.jax is not jax


def test_context_restores_the_solver_module():
    with solver_loop.fixed_trip_loop(3):
        assert mjx_solver.jax is not jax
        assert mjx_solver.jax.lax.scan is jax.lax.scan and mjx_solver.jax.numpy is jax.numpy
    assert mjx_solver.jax is jax
    with pytest.raises(KeyError):
        with solver_loop.fixed_trip_loop(3):
            raise KeyError("inside")
    assert mjx_solver.jax is jax


_SCENE = """
<mujoco>
  <option timestep="0.005" iterations="6" ls_iterations="6" solver="Newton" cone="pyramidal"/>
  <worldbody>
    <geom type="plane" size="1 1 0.1"/>
    <body pos="0 0 0.1"><freejoint/><geom type="box" size="0.03 0.03 0.03" mass="0.1"/></body>
    <body pos="0.2 0 0.1"><freejoint/><geom type="sphere" size="0.03" mass="0.1"/></body>
  </worldbody>
</mujoco>
"""


def test_fixed_solver_loop_steps_mjx_as_its_while_loop_does():
    """MJX's own solver, traced both ways, on a batch of a small scene with contacts: a box and a
    ball dropped onto a plane from different heights and with different spins."""
    model = mujoco.MjModel.from_xml_string(_SCENE)
    mx = mjx.put_model(model)
    rng = np.random.default_rng(0)
    qpos = np.tile(model.qpos0, (4, 1))
    qpos[:, 2] = qpos[:, 9] = 0.03 + rng.uniform(0.0, 0.02, 4)
    qvel = rng.normal(scale=1.0, size=(4, model.nv))
    data = jax.jit(jax.vmap(lambda q, v: mjx.make_data(mx).replace(qpos=q, qvel=v)))(
        jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32))

    def rollout(choice):
        def run(d):
            def substep(d, _):
                return mjx.step(mx, d), None

            with solver_loop.loop_context(model.opt.iterations, choice):
                return jax.lax.scan(substep, d, None, length=40)[0]

        lowered = jax.jit(jax.vmap(run)).lower(data)
        return lowered.compile()(data), lowered.as_text()

    d_while, hlo_while = rollout("while")
    d_fixed, hlo_fixed = rollout("fixed")
    assert hlo_fixed != hlo_while  # the switch really changed the program
    assert np.abs(np.asarray(d_while.qfrc_constraint)).max() > 1e-3  # contacts: the solver had work
    for name in ("qpos", "qvel", "qacc", "qfrc_constraint"):
        a, b = np.asarray(getattr(d_fixed, name)), np.asarray(getattr(d_while, name))
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, err_msg=name)


def test_env_physics_step_follows_the_switch(monkeypatch):
    """The env traces its substeps under the switch (lowered only: no compile)."""
    env = envs.make("transfer_cube", render=False)
    state = jax.eval_shape(jax.vmap(env.reset), jax.random.split(jax.random.key(3), 2))
    actions = state.obs["qpos"]
    texts = {}
    for choice in ("while", "fixed"):
        monkeypatch.setenv(solver_loop.ENV_VAR, choice)
        texts[choice] = jax.jit(jax.vmap(env.physics_step)).lower(state.data, actions).as_text()
    assert texts["while"] != texts["fixed"]
    assert mjx_solver.jax is jax
