"""A trained policy one control step at a time, for a robot or another simulator (README shows use).

Images are uint8 ``{camera: [H, W, 3]}`` over the run's cameras (or ``[C, H, W, 3]`` in their
order) at any size, fitted like the training data (``episodes.fit_image``); ``qpos`` holds raw joint
positions. Chunks become actions by the run's ``eval`` execution (``ensemble_step`` or n actions per
chunk). A step is one jitted program on JAX's default device.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from wavelet_jax import checkpoint as ckpt
from wavelet_jax.data.episodes import fit_image
from wavelet_jax.models.xla import compile_options


@dataclasses.dataclass(frozen=True)
class Execution:
    mode: str = "ensemble"  # ensemble | chunk
    k: float = 0.01  # temporal-ensembling decay
    chunk_steps: int = 10  # actions executed per query in chunk mode

    def __post_init__(self):
        if self.mode not in ("ensemble", "chunk"):
            raise ValueError(f"execution mode must be 'ensemble' or 'chunk', got {self.mode!r}")
        if self.mode == "chunk" and self.chunk_steps < 1:
            raise ValueError(f"chunk_steps must be >= 1, got {self.chunk_steps}")
        if self.k < 0:
            raise ValueError(f"ensembling k must be >= 0, got {self.k}")


def execution_of(config) -> Execution:
    """The execution of a run config's ``eval`` section."""
    ev = config.eval
    return Execution(mode=ev.execution, k=float(ev.ensemble_k), chunk_steps=int(ev.chunk_steps))


def predict_chunk(pdef, stats, variables, memory, images, qpos) -> jax.Array:
    """Raw action chunks [N, H, D] of images uint8 [N, C, H, W, 3] and raw qpos [N, Dq]."""
    return stats.unnormalize_actions(pdef.act(variables, images, stats.normalize_qpos(qpos), memory))


def ensemble_step(acc_w, acc_a, chunk, t, k: float):
    """ACT's temporal ensembling at step t: the chunk [N, H, D] predicted at t joins, weighted
    exp(-k t), the sums over the chunks covering steps t .. t+H-1 (acc_w [N, H], acc_a [N, H, D]);
    -> (step t's action [N, D], both sums shifted to start at step t + 1)."""
    w = jnp.exp(-k * jnp.asarray(t, jnp.float32))
    acc_w, acc_a = acc_w + w, acc_a + w * chunk.astype(jnp.float32)
    shift = lambda x: jnp.concatenate([x[:, 1:], jnp.zeros_like(x[:, :1])], axis=1)  # noqa: E731
    return acc_a[:, 0] / acc_w[:, 0:1], shift(acc_w), shift(acc_a)


class Policy:
    """One seed of a trained run, stateful across the steps of an episode (see the module docstring)."""

    def __init__(self, loaded: ckpt.LoadedPolicy, execution: Execution | None = None):
        pdef, stats, config = loaded.pdef, loaded.stats, loaded.config
        self.config, self.step, self.seed = config, loaded.step, loaded.seeds[0]
        self.cameras, self.image_size = tuple(config.cameras), tuple(config.image_size)
        self.execution = ex = execution or execution_of(config)
        self.variables = loaded.seed_variables(0)
        H, D = int(config.horizon), int(np.size(stats.action_mean))
        self._empty = (jnp.zeros((1, H), jnp.float32), jnp.zeros((1, H, D), jnp.float32))

        def act(variables, memory, carry, images, qpos, t):
            query = lambda: predict_chunk(pdef, stats, variables, memory, images[None], qpos[None])  # noqa: E731
            if ex.mode == "ensemble":
                action, *carry = ensemble_step(*carry, query(), t, ex.k)
                return action[0], tuple(carry)
            n = min(ex.chunk_steps, H)
            chunk = jax.lax.cond(t % n == 0, lambda: query().astype(jnp.float32), lambda: carry[1])
            return chunk[0, t % n], (carry[0], chunk)

        self._encode = jax.jit(pdef.encode_world, compiler_options=compile_options())
        self._act = jax.jit(act, compiler_options=compile_options())
        self.memory = None

    def _frames(self, views) -> np.ndarray:
        if isinstance(views, Mapping):
            missing = [c for c in self.cameras if c not in views]
            if missing:
                raise ValueError(f"images lack camera(s) {missing}; the policy sees {self.cameras}")
            views = [views[c] for c in self.cameras]
        if len(views) != len(self.cameras):
            raise ValueError(f"{len(views)} camera images given; the policy sees {self.cameras}")
        return np.stack([fit_image(np.asarray(v), self.image_size, f"camera '{c}'") for c, v in zip(self.cameras, views)])

    def reset(self, background) -> None:
        """Starts an episode: encodes the background images (World Prior Memory) and clears the
        chunks of the previous episode."""
        self.memory = self._encode(self.variables, self._frames(background)[None])
        self._carry, self._t = self._empty, 0

    def select_action(self, images, qpos) -> np.ndarray:
        """The action [D] of this step from the camera images and the raw qpos [Dq]."""
        if self.memory is None:
            raise RuntimeError("call policy.reset(background) before the first select_action")
        action, self._carry = self._act(self.variables, self.memory, self._carry, self._frames(images),
                                        jnp.asarray(qpos, jnp.float32), jnp.int32(self._t))
        self._t += 1
        return np.asarray(action)


def load_policy(workdir: str | os.PathLike, seed: int = 0, checkpoint: str | int = "best",
                execution: Execution | None = None) -> Policy:
    """The policy of seed index ``seed`` of a workdir (as ``evaluate.py --seeds``) at ``checkpoint``
    (best, latest or a step), executed as the run's config says unless ``execution`` is given."""
    return Policy(ckpt.load_policy(workdir, checkpoint, [int(seed)]), execution)
