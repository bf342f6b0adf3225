"""Batched evaluation rollouts: N episodes, physics + rendering + policy in one jitted ``lax.scan``.

A controller has ``horizon`` (chunk length), ``start(params, states) -> cstate`` (once after reset)
and ``query(params, cstate, states, t) -> [N, horizon, 14]`` raw actions. Execution: ``ensemble``
(ACT's temporal ensembling: step t's action averages every chunk covering t, weighted exp(-k i),
i = 0 the oldest) or ``chunk`` (query every n steps, execute n actions open-loop).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wavelet_jax.deploy import Execution, ensemble_step, execution_of, predict_chunk
from wavelet_jax.models.xla import compile_options

__all__ = ["Execution", "PolicyController", "execution_of", "make_env", "make_rollout", "run_episodes",
           "TrainingEvaluator"]


def make_env(config, **overrides):
    """The environment of a run config (task, images, cameras, ``env``), ``overrides`` applied."""
    import envs

    env_cfg = dict(config.env.to_dict(), **overrides)
    env_cfg["bg_occlusion"] = tuple(env_cfg["bg_occlusion"])
    return envs.make(config.task, image_size=tuple(config.image_size), cameras=tuple(config.cameras), **env_cfg)


def stack_cameras(views: dict, cameras: Sequence[str]) -> jax.Array:
    """{camera: [N, H, W, 3]} -> [N, C, H, W, 3] in ``cameras`` order."""
    return jnp.stack([views[c] for c in cameras], axis=1)


@dataclasses.dataclass(frozen=True)
class PolicyController:
    """A trained policy (``PolicyDef`` + normalisation statistics) as a rollout controller."""

    pdef: Any
    stats: Any
    cameras: tuple[str, ...]

    @property
    def horizon(self) -> int:
        return int(self.pdef.cfg.horizon)

    def start(self, variables, states):
        backgrounds = stack_cameras(states.obs["background"], self.cameras)
        return self.pdef.encode_world(variables, backgrounds)

    def query(self, variables, memory, states, t):
        images = stack_cameras(states.obs["images"], self.cameras)
        return predict_chunk(self.pdef, self.stats, variables, memory, images, states.obs["qpos"])


def make_rollout(env, controller, execution: Execution, num_steps: int | None = None, video_episodes: int = 0):
    """-> jitted ``rollout(params, keys[N]) -> dict`` with per-episode results:

    ``stages`` bool [N, 3] (reached at any step), ``max_reward`` [N], ``stage_curve`` bool [T, N, 3]
    (cumulative stages after each step), ``actions`` [T, N, D] (those executed) and, if ``video_episodes`` > 0, ``frames`` uint8
    [T, V, C, H, W, 3] of the first V episodes (all env cameras, in ``env.camera_names`` order).
    """
    T = int(num_steps or env.episode_length)
    step = jax.vmap(env.step)
    cams = tuple(env.camera_names)
    V = int(video_episodes)

    def record(states):
        out = {"stages": states.metrics["stages"], "reward": states.metrics["reward"]}
        if V:
            out["frames"] = stack_cameras(states.obs["images"], cams)[:V]
        return out

    def rollout(params, keys):
        states = jax.vmap(env.reset)(keys)
        cstate = controller.start(params, states)
        if execution.mode == "ensemble":
            Hc = controller.horizon
            n = keys.shape[0]
            acc_w = jnp.zeros((n, Hc), jnp.float32)
            acc_a = jnp.zeros((n, Hc, env.action_size), jnp.float32)

            def body(carry, t):
                states, acc_w, acc_a = carry
                chunk = controller.query(params, cstate, states, t)
                action, acc_w, acc_a = ensemble_step(acc_w, acc_a, chunk, t, execution.k)
                states = step(states, action)
                return (states, acc_w, acc_a), dict(record(states), actions=action)

            (states, _, _), outs = jax.lax.scan(body, (states, acc_w, acc_a), jnp.arange(T))
        else:
            n_exec = min(execution.chunk_steps, controller.horizon)
            n_outer = math.ceil(T / n_exec)

            def outer(states, i):
                chunk = controller.query(params, cstate, states, i * n_exec)

                def inner(states, j):
                    states = step(states, chunk[:, j])
                    return states, dict(record(states), actions=chunk[:, j])

                return jax.lax.scan(inner, states, jnp.arange(n_exec))

            states, outs = jax.lax.scan(outer, states, jnp.arange(n_outer))
            outs = jax.tree.map(lambda x: x.reshape((n_outer * n_exec,) + x.shape[2:])[:T], outs)
        result = {
            "stages": outs["stages"].any(axis=0),
            "max_reward": outs["reward"].max(axis=0),
            "stage_curve": outs["stages"],
            "actions": outs["actions"],
        }
        if V:
            result["frames"] = outs["frames"]
        return result

    return jax.jit(rollout, compiler_options=compile_options())


def episode_keys(seed: int, n: int) -> jax.Array:
    """The test episodes: the same N spawn keys for every policy and seed evaluated with ``seed``."""
    return jax.random.split(jax.random.key(int(seed)), n)


def run_episodes(rollout, params, num_episodes: int, batch_size: int, seed: int, progress=None, keys=None) -> dict:
    """Runs ``num_episodes`` in chunks of ``batch_size`` (the last chunk padded and trimmed, so one
    compiled program serves every chunk) -> numpy results concatenated over episodes. ``keys``
    (reset keys [num_episodes]) replaces the test episodes of ``seed``."""
    keys = episode_keys(seed, num_episodes) if keys is None else keys
    n_chunks = math.ceil(num_episodes / batch_size)
    outs = []
    for c in range(n_chunks):
        k = keys[c * batch_size:(c + 1) * batch_size]
        valid = k.shape[0]
        if valid < batch_size:
            k = jnp.concatenate([k, jnp.repeat(k[-1:], batch_size - valid, axis=0)])
        out = jax.device_get(rollout(params, k))
        outs.append({key: (v[:valid] if key in ("stages", "max_reward") else v) for key, v in out.items()})
        if progress is not None:
            progress.update(valid)
    result = {
        "stages": np.concatenate([o["stages"] for o in outs]),
        "max_reward": np.concatenate([o["max_reward"] for o in outs]),
    }
    if "frames" in outs[0]:
        v = outs[0]["frames"].shape[1]
        result["frames"] = outs[0]["frames"]
        result["stage_curve"] = outs[0]["stage_curve"][:, :v]
    return result


class TrainingEvaluator:
    """Success rates during training (``config.eval.every``): built once, compiled once, then called with
    the variables of every seed (leading axis S) every M steps. ``run`` plays one seed's test episodes
    (``evaluate_workdir`` takes the run's evaluator to reuse its program); ``use_program`` gives it ahead."""

    def __init__(self, config, pdef, stats):
        self.env = make_env(config)
        ev = config.eval
        self.episodes, self.batch_size, self.seed = int(ev.episodes), int(min(ev.batch_size, ev.episodes)), int(ev.seed)
        ctrl = PolicyController(pdef, stats, tuple(config.cameras))
        self.rollout = make_rollout(self.env, ctrl, execution_of(config))
        self.program, self._wait = None, None

    def program_args(self, variables) -> tuple:
        """``rollout``'s arguments for one seed's ``variables`` (abstract ones will do), to compile it ahead."""
        return variables, episode_keys(self.seed, self.batch_size)

    def use_program(self, wait) -> None:
        """``wait() -> program | None``: ``rollout`` compiled (ahead) for ``program_args``, taken at the first call."""
        self._wait = wait

    def run(self, variables, progress=None) -> dict:
        """``run_episodes`` of one seed's ``variables`` on this evaluation's test episodes, by one program
        compiled for their shapes (so the run's device arrays and a checkpoint's host arrays share it)."""
        if self.program is None and self._wait is not None:
            self.program, self._wait = self._wait(), None
        if self.program is None:
            shapes = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype), variables)
            self.program = self.rollout.lower(*self.program_args(shapes)).compile()
        try:
            return run_episodes(self.program, variables, self.episodes, self.batch_size, self.seed, progress)
        except (TypeError, ValueError):  # refused before running: another layout (e.g. seeds on several devices)
            return run_episodes(self.rollout, variables, self.episodes, self.batch_size, self.seed, progress)

    def __call__(self, variables) -> dict:
        num_seeds = jax.tree.leaves(variables)[0].shape[0]
        rates = np.asarray([100.0 * self.run(jax.tree.map(lambda x: x[i], variables))["stages"].mean(axis=0)
                            for i in range(num_seeds)])  # [S, 3]
        return {f"success_{name}": rates[:, j] for j, name in enumerate(self.env.stage_names)}
