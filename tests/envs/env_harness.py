"""Compiled entry points shared by the env tests (compiling MJX dominates their run time).

Per task: `start` (reset, optionally moved to a hand-placed qpos and preset stages) and `rollout`
(CHUNK control steps in one jitted scan, returning a per-step trace). Longer runs are chunked so a
single compilation serves every test of the task.
"""

import jax
import jax.numpy as jnp
import numpy as np

import envs

CHUNK = 20


class Harness:
    def __init__(self, task: str):
        self.env = env = envs.make(task, render=False)
        self.nq = env.mj_model.nq

        def start(key, qpos, use_qpos, stages):
            state = env.reset(key)
            qpos = jnp.where(use_qpos, qpos, state.data.qpos)
            return env.set_state(state, qpos, stages=stages)

        def rollout(state, actions):
            def body(s, a):
                s = env.step(s, a)
                trace = {
                    "qpos": s.data.qpos,
                    "obs_qpos": s.obs["qpos"],
                    "stages": s.metrics["stages"],
                    "conditions": s.metrics["conditions"],
                    "reward": s.reward,
                    "touch": env.touch_matrix(s.data),
                    "disturbed": s.info["disturbed"],
                    "done": s.done,
                }
                return s, trace

            return jax.lax.scan(body, state, actions)

        # Compiled ahead of time (conftest builds harnesses in background threads).
        key = jax.random.PRNGKey(0)
        args = (key, jnp.zeros(self.nq, jnp.float32), jnp.array(False), jnp.zeros(3, bool))
        self._start = jax.jit(start).lower(*args).compile()
        template = self._start(*args)
        actions = jnp.zeros((CHUNK, 14), jnp.float32)
        self._rollout = jax.jit(rollout).lower(template, actions).compile()

    def start(self, seed: int = 0, qpos=None, stages=None):
        use = qpos is not None
        qpos = np.zeros(self.nq, np.float32) if qpos is None else np.asarray(qpos, np.float32)
        stages = np.zeros(3, bool) if stages is None else np.asarray(stages, bool)
        return self._start(jax.random.PRNGKey(seed), jnp.asarray(qpos), jnp.array(use), jnp.asarray(stages))

    def run(self, state, actions):
        """Step through actions [T, 14]; -> (final state, trace of numpy arrays with leading T)."""
        actions = np.asarray(actions, np.float32)
        t = len(actions)
        pad = (-t) % CHUNK
        if pad:
            actions = np.concatenate([actions, np.repeat(actions[-1:], pad, axis=0)])
        traces = []
        for c in range(len(actions) // CHUNK):
            state, tr = self._rollout(state, jnp.asarray(actions[c * CHUNK : (c + 1) * CHUNK]))
            traces.append(jax.tree.map(np.asarray, tr))
        trace = jax.tree.map(lambda *x: np.concatenate(x)[:t], *traces)
        return state, trace

    def touching(self, trace, a: str, b: str) -> np.ndarray:
        """bool [T]: groups a and b touch at each step of a trace."""
        g = self.env.contact_groups
        return trace["touch"][:, g.index(a), g.index(b)]

    def object_pos(self, trace, name: str) -> np.ndarray:
        adr = self.env.ids.object_qpos[name]
        return trace["qpos"][:, adr : adr + 3]


def random_walk(env, steps: int, seed: int, rho=0.98, sigma=0.05, gripper_sigma=0.1) -> np.ndarray:
    """The soak's mean-reverting random walk around the start pose: actions [steps, 14]."""
    rng = np.random.default_rng(seed)
    start = np.asarray(env.start_action())
    scale = np.r_[[sigma] * 6, gripper_sigma, [sigma] * 6, gripper_sigma]
    a = start.copy()
    out = []
    for _ in range(steps):
        a = np.clip(start + rho * (a - start) + scale * rng.standard_normal(14), env.action_low, env.action_high)
        out.append(a)
    return np.array(out, np.float32)
