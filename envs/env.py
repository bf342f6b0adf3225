"""Batched functional environment API (MuJoCo Playground style) for the four bimanual tasks.

Physics runs `n_substeps` MJX steps per control step in a `lax.scan`. As after `mujoco.mj_step`, the
position-dependent fields of `state.data` (xpos, geom_xpos, contacts, cameras) describe the start of
the last substep, one physics step behind qpos; stage flags and images both read them, so they agree.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs import cpu_linalg, scene, warp_impl
from envs.render import Renderer, square_occlusion
from envs import tasks as tasks_lib
from envs.tasks import base as task_base

ACTION_SIZE = 14


@flax.struct.dataclass
class EnvState:
    """State of one environment (add a leading batch axis with jax.vmap).

    data: mjx.Data; obs: {"qpos": f32 [14], "images": {cam: u8 [H, W, 3]}, "background": {cam: u8
    [H, W, 3]}}; reward: f32 [] (ACT's 0-4 reward of this step); done: bool []; metrics: {"stages":
    bool [3], "conditions": bool [3] (this step's, before latching), "reward": f32 [], "max_reward":
    f32 [], "success": bool []}; info: {"step": i32 [], "table_rgba": f32 [4], "spawn": f32 [n_obj, 3],
    "disturbed": bool [n_obj] (touched by a pad or another object in any substep so far), "task": task counters}.
    """

    data: mjx.Data
    obs: dict
    reward: jax.Array
    done: jax.Array
    metrics: dict
    info: dict


@dataclasses.dataclass(frozen=True)
class EnvIds:
    """Handy model indices (numpy int arrays / ints) for scripted policies, replay and tests.

    arm_qpos: [2, 6] qpos addresses of each arm's joints (left, right); arm_dof: [2, 6] dof addresses;
    finger_qpos, finger_dof: [2, 2] qpos and dof addresses of (left finger, right finger) per arm;
    object_qpos: {obj: first qpos address of its free joint (pos 3 + quat 4)}; object_body: {obj: body
    id}; object_geoms: {obj: [geom ids]}; pad_geoms: {arm: [left pad, right pad] geom ids}; table_geoms:
    [geom ids recoloured by the table colour]; gripper_site / pinch_site: {arm: site id} (gripper frame
    origin, pad centre); cameras: {name: camera id}.
    """

    arm_qpos: np.ndarray
    arm_dof: np.ndarray
    finger_qpos: np.ndarray
    finger_dof: np.ndarray
    object_qpos: dict
    object_body: dict
    object_geoms: dict
    pad_geoms: dict
    table_geoms: np.ndarray
    gripper_site: dict
    pinch_site: dict
    cameras: dict


def _id(model, objtype, name: str) -> int:
    i = mujoco.mj_name2id(model, objtype, name)
    if i < 0:
        raise ValueError(f"{objtype.name.removeprefix('mjOBJ_').lower()} {name!r} not found in the model")
    return i


def _build_ids(model: mujoco.MjModel, task: task_base.Task) -> EnvIds:
    J, G, B, S = mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_GEOM, mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_SITE
    arm_j = np.array([[_id(model, J, f"{a}/{j}") for j in scene.ARM_JOINTS] for a in scene.ARMS])
    fing_j = np.array([[_id(model, J, f"{a}/{f}_finger") for f in ("left", "right")] for a in scene.ARMS])
    obj_body = {o.name: _id(model, B, o.name) for o in task.objects}
    obj_geoms = {
        name: np.flatnonzero(model.geom_bodyid == b).astype(np.int32) for name, b in obj_body.items()
    }
    return EnvIds(
        arm_qpos=model.jnt_qposadr[arm_j],
        arm_dof=model.jnt_dofadr[arm_j],
        finger_qpos=model.jnt_qposadr[fing_j],
        finger_dof=model.jnt_dofadr[fing_j],
        object_qpos={o.name: int(model.jnt_qposadr[_id(model, J, o.name)]) for o in task.objects},
        object_body=obj_body,
        object_geoms=obj_geoms,
        pad_geoms={a: np.array([_id(model, G, f"{a}/{f}_pad") for f in ("left", "right")]) for a in scene.ARMS},
        table_geoms=np.array([_id(model, G, "table"), _id(model, G, "table_frame")]),
        gripper_site={a: _id(model, S, f"{a}/gripper") for a in scene.ARMS},
        pinch_site={a: _id(model, S, f"{a}/pinch") for a in scene.ARMS},
        cameras={model.camera(i).name: i for i in range(model.ncam)},
    )


def _check_pair(value, name: str, kind=float) -> tuple:
    try:
        a, b = value
        return kind(a), kind(b)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair, got {value!r}") from None


class Env:
    """One task's environment. Build with `envs.make(task, **overrides)`; all methods are pure.

    Args:
      task: one of envs.TASKS.
      control_hz: control rate (the paper's 20 Hz); 1 / control_hz must be a multiple of the physics
        timestep.
      episode_length: control steps per episode (default: the task's duration at control_hz: 160 for
        transfer_cube and insertion (ACT's 8 s), 240 for transfer_plus and stack_two_blocks (12 s)).
      image_size: (H, W) of rendered images.
      cameras: camera names rendered into obs["images"] / obs["background"] (see envs.CAMERAS).
      render: False (or cameras=()) skips rendering: obs["images"] and obs["background"] are {}.
      table_color: a name in scene.TABLE_COLORS, or a tuple of names sampled uniformly per episode.
      bg_occlusion: None or (lo, hi): a square of random area fraction in [lo, hi] at a random place
        blacks out part of each background image (not the live images).
      physics: scene.Physics; further keyword arguments override its fields (timestep=0.004, ...).
      impl: MJX's implementation of the physics: "jax" (default; any backend, bit-reproducible on a
        CPU) or "warp" (MuJoCo Warp's kernels, for NVIDIA GPUs; needs warp-lang, and one jax.vmap
        over environments; see envs/warp_impl.py).
      max_worlds: impl="warp" only: the most environments one vmapped batch may hold (it sizes the
        batch's shared contact buffer).
    """

    def __init__(
        self,
        task: str,
        *,
        control_hz: float = 20.0,
        episode_length: int | None = None,
        image_size: Sequence[int] = (480, 640),
        cameras: Sequence[str] = ("top",),
        render: bool = True,
        table_color: str | Sequence[str] = "default",
        bg_occlusion: Sequence[float] | None = None,
        physics: scene.Physics | None = None,
        impl: str = "jax",
        max_worlds: int = 1024,
        **physics_overrides,
    ):
        # Before any program of this env is lowered: batched CPU factorisations through HLO, since
        # jaxlib's LAPACK batching can deadlock XLA's thread pool (envs/cpu_linalg.py).
        cpu_linalg.install()
        self.task = tasks_lib.get_task(task)
        self.task_name = task
        unknown = set(physics_overrides) - {f.name for f in dataclasses.fields(scene.Physics)}
        if unknown:
            raise TypeError(f"envs.make({task!r}): unknown override(s) {sorted(unknown)}")
        self.physics = dataclasses.replace(physics or scene.Physics(), **physics_overrides)
        self.mj_model = tasks_lib.build_model(task, self.physics)
        self.impl = warp_impl.check_impl(impl)
        if isinstance(max_worlds, bool) or not isinstance(max_worlds, int) or max_worlds < 1:
            raise ValueError(f"max_worlds must be a positive int, got {max_worlds!r}")
        self.max_worlds = max_worlds
        # The implementation is always named: with impl left out, MJX may pick Warp on an NVIDIA GPU.
        self.mjx_model = mjx.put_model(self.mj_model, impl=self.impl)
        if self.impl == "warp":
            self.mjx_model = warp_impl.quiet_iteration_limits(self.mjx_model)

        if control_hz <= 0:
            raise ValueError(f"control_hz must be positive, got {control_hz}")
        ratio = 1.0 / (control_hz * self.physics.timestep)
        self.n_substeps = int(round(ratio))
        if self.n_substeps < 1 or abs(ratio - self.n_substeps) > 1e-6:
            raise ValueError(
                f"control period 1/{control_hz} s is not a multiple of the physics timestep "
                f"{self.physics.timestep} s"
            )
        self.control_dt = self.n_substeps * self.physics.timestep
        if episode_length is None:
            episode_length = int(round(self.task.episode_seconds / self.control_dt))
        if int(episode_length) < 1:
            raise ValueError(f"episode_length must be >= 1, got {episode_length}")
        self.episode_length = int(episode_length)
        self.stage_names = self.task.stage_names
        self.object_names = self.task.object_names

        self.image_size = _check_pair(image_size, "image_size", int)
        if min(self.image_size) < 1:
            raise ValueError(f"image_size must be positive, got {image_size}")
        cameras = tuple(cameras)
        for c in cameras:
            if c not in scene.CAMERAS:
                raise ValueError(f"unknown camera {c!r}; expected some of {scene.CAMERAS}")
        self.render_enabled = bool(render) and len(cameras) > 0
        self.camera_names = cameras if self.render_enabled else ()

        names = (table_color,) if isinstance(table_color, str) else tuple(table_color)
        if not names:
            raise ValueError("table_color: empty tuple of colour names")
        self.table_colors = names
        self._table_rgba = jnp.asarray(np.stack([scene.table_rgba(n) for n in names]))

        if bg_occlusion is not None:
            lo, hi = _check_pair(bg_occlusion, "bg_occlusion")
            if not 0.0 <= lo <= hi <= 1.0:
                raise ValueError(f"bg_occlusion area fractions must satisfy 0 <= lo <= hi <= 1, got {bg_occlusion}")
            bg_occlusion = (lo, hi)
        self.bg_occlusion = bg_occlusion

        self.ids = _build_ids(self.mj_model, self.task)
        self.contact_groups = task_base.ContactGroups.build(self.mj_model, self.task.contact_groups())

        # Static arrays for actions and qpos assembly.
        self._joint_lo = np.tile(scene.ARM_JOINT_RANGES[:, 0], 2).astype(np.float32)
        self._joint_hi = np.tile(scene.ARM_JOINT_RANGES[:, 1], 2).astype(np.float32)
        self._object_of_geom = np.full(self.mj_model.ngeom, -1, dtype=np.int32)
        for i, name in enumerate(self.object_names):
            self._object_of_geom[self.ids.object_geoms[name]] = i
        self._object_mask = self._object_of_geom >= 0
        self._table_geom_mask = np.zeros(self.mj_model.ngeom, dtype=bool)
        self._table_geom_mask[self.ids.table_geoms] = True
        self._geom_rgba = np.asarray(self.mj_model.geom_rgba, dtype=np.float32)
        jax_data = mjx.make_data(mjx.put_model(self.mj_model, impl="jax"), impl="jax")
        if self.impl == "warp":
            # Per environment, as many contact slots and constraint rows as the JAX data has.
            self._data0 = mjx.make_data(
                self.mj_model, impl="warp", naconmax=max_worlds * int(jax_data._impl.contact.dist.shape[0]),
                njmax=max(int(jax_data._impl.efc_J.shape[0]), 1),
            )  # no contact is filled (nacon = 0) until the first step
        else:
            # Contacts are first computed by the first step; until then no contact may read as touching.
            far = jnp.full_like(jax_data._impl.contact.dist, 1e6)
            self._data0 = jax_data.tree_replace({"_impl.contact.dist": far})

        self._renderer = None
        if self.render_enabled:
            self._renderer = Renderer(self.mj_model, self.camera_names, *self.image_size)

    # --------------------------------------------------------------------------------------------
    # Actions and joint-space helpers.

    @property
    def action_size(self) -> int:
        return ACTION_SIZE

    @property
    def action_low(self) -> np.ndarray:
        """f32 [14]: lower action bounds (joint range minima, gripper 0)."""
        return np.concatenate([self._joint_lo.reshape(2, 6), np.zeros((2, 1), np.float32)], axis=1).reshape(-1)

    @property
    def action_high(self) -> np.ndarray:
        """f32 [14]: upper action bounds (joint range maxima, gripper 1)."""
        return np.concatenate([self._joint_hi.reshape(2, 6), np.ones((2, 1), np.float32)], axis=1).reshape(-1)

    def start_action(self) -> jax.Array:
        """Action f32 [14] holding the start pose (ACT's start joints, fingers at 0.024)."""
        g = scene.gripper_normalize(scene.START_FINGER)
        arm = np.r_[scene.START_ARM_QPOS, g]
        return jnp.asarray(np.r_[arm, arm], dtype=jnp.float32)

    def ctrl_from_action(self, action: jax.Array) -> jax.Array:
        """Actuator controls [16] from an action [14] (clipped to the joint ranges and [0, 1] gripper).

        Per arm: 6 joint targets, then finger targets (+x, -x) with x = CLOSE + g (OPEN - CLOSE).
        """
        action = jnp.asarray(action, dtype=jnp.float32)
        if action.shape != (ACTION_SIZE,):
            raise ValueError(f"action has shape {action.shape}; expected ({ACTION_SIZE},) (vmap for batches)")
        a = action.reshape(2, 7)
        joints = jnp.clip(a[:, :6], self._joint_lo.reshape(2, 6), self._joint_hi.reshape(2, 6))
        x = scene.gripper_unnormalize(jnp.clip(a[:, 6], 0.0, 1.0))
        return jnp.concatenate([joints, x[:, None], -x[:, None]], axis=1).reshape(-1)

    def qpos_obs(self, qpos: jax.Array) -> jax.Array:
        """Observation qpos f32 [14] from the full qpos [nq]: per arm 6 joints + normalised gripper."""
        joints = qpos[self.ids.arm_qpos]  # [2, 6]
        g = scene.gripper_normalize(qpos[self.ids.finger_qpos[:, 0]])  # [2]
        return jnp.concatenate([joints, g[:, None]], axis=1).reshape(-1).astype(jnp.float32)

    def make_qpos(self, arms: jax.Array | None = None, objects: jax.Array | None = None) -> jax.Array:
        """Full qpos [nq] from arm qpos [14] (6 joints + normalised gripper per arm; default: start
        pose) and object poses [n_obj, 3] (positions, identity orientation) or [n_obj, 7] (pos + quat
        w,x,y,z) in the order of env.object_names (default: the model's reference poses)."""
        qpos = jnp.asarray(self.mj_model.qpos0, dtype=jnp.float32)
        arms = self.start_action() if arms is None else jnp.asarray(arms, dtype=jnp.float32)
        if arms.shape != (ACTION_SIZE,):
            raise ValueError(f"make_qpos: arms has shape {arms.shape}; expected ({ACTION_SIZE},)")
        a = arms.reshape(2, 7)
        x = scene.gripper_unnormalize(a[:, 6])
        qpos = qpos.at[self.ids.arm_qpos.reshape(-1)].set(a[:, :6].reshape(-1))
        qpos = qpos.at[self.ids.finger_qpos[:, 0]].set(x).at[self.ids.finger_qpos[:, 1]].set(-x)
        if objects is not None:
            objects = jnp.asarray(objects, dtype=jnp.float32)
            n = len(self.object_names)
            if objects.shape not in ((n, 3), (n, 7)):
                raise ValueError(f"make_qpos: objects has shape {objects.shape}; expected ({n}, 3) or ({n}, 7)")
            if objects.shape[1] == 3:
                objects = jnp.concatenate([objects, jnp.tile(jnp.array([1.0, 0, 0, 0]), (n, 1))], axis=1)
            for i, name in enumerate(self.object_names):
                adr = self.ids.object_qpos[name]
                qpos = qpos.at[adr : adr + 7].set(objects[i])
        return qpos

    def object_poses(self, data: mjx.Data) -> jax.Array:
        """Object poses [n_obj, 7] (pos, quat w,x,y,z) from data.qpos."""
        return jnp.stack([data.qpos[a : a + 7] for a in self.ids.object_qpos.values()])

    # --------------------------------------------------------------------------------------------
    # Reset / step.

    def reset(self, key: jax.Array) -> EnvState:
        """A new episode: objects spawned from `key`, arms at the start pose, table colour sampled."""
        k_spawn, k_rest = jax.random.split(key)
        spawn = self.task.spawn(k_spawn)
        return self.reset_to(k_rest, self.make_qpos(objects=spawn))

    def reset_to(self, key: jax.Array, qpos: jax.Array, qvel: jax.Array | None = None,
                 action: jax.Array | None = None) -> EnvState:
        """A new episode from full qpos [nq] (see make_qpos) and qvel [nv] (default 0); `key` samples
        the table colour and background occlusion; `action` [14] defaults to holding qpos's arm pose."""
        qpos, qvel, ctrl = self._physics_state("reset_to", qpos, qvel, action)
        data = self._data0.replace(qpos=qpos, qvel=qvel, ctrl=ctrl)
        # Body, geom and site frames (for planners and images) and cameras (for images). Contacts and
        # dynamics are left for the first step, which recomputes everything from qpos anyway.
        if self.impl == "warp":
            data = mjx.forward(self.mjx_model, data)  # Warp has no camlight of its own
        else:
            data = mjx.kinematics(self.mjx_model, data)
            if self.render_enabled:
                data = mjx.com_pos(self.mjx_model, data)
                data = mjx.camlight(self.mjx_model, data)

        k_color, k_occ = jax.random.split(key)
        color = jax.random.randint(k_color, (), 0, len(self.table_colors))
        table_rgba = self._table_rgba[color]
        n_obj = len(self.object_names)
        obs = {"qpos": self.qpos_obs(data.qpos), "images": {}, "background": {}}
        if self.render_enabled:
            obs["images"] = self._render(data, table_rgba, hide_objects=False)
            background = self._render(data, table_rgba, hide_objects=True)
            if self.bg_occlusion is not None:
                background = self._occlude(k_occ, background)
            obs["background"] = background
        zero = jnp.float32(0.0)
        metrics = {
            "stages": jnp.zeros(3, bool),
            "conditions": jnp.zeros(3, bool),
            "reward": zero,
            "max_reward": zero,
            "success": jnp.array(False),
        }
        info = {
            "step": jnp.int32(0),
            "table_rgba": table_rgba,
            "spawn": self.object_poses(data)[:, :3],
            "disturbed": jnp.zeros(n_obj, bool),
            "task": self.task.init_carry(),
        }
        return EnvState(data=data, obs=obs, reward=zero, done=jnp.array(False), metrics=metrics, info=info)

    def set_state(self, state: EnvState, qpos: jax.Array, qvel: jax.Array | None = None,
                  action: jax.Array | None = None, stages: jax.Array | None = None) -> EnvState:
        """`state` with qpos [nq] / qvel [nv] (default 0) / ctrl replaced (and obs["qpos"]; `stages`
        bool [3] replaces the latched stages). `action` [14] defaults to holding qpos's arm pose. The
        position-dependent data fields and images refresh at the next step; `reset_to` gives a fresh
        episode with matching images.
        """
        qpos, qvel, ctrl = self._physics_state("set_state", qpos, qvel, action)
        data = state.data.replace(qpos=qpos, qvel=qvel, ctrl=ctrl, qacc_warmstart=jnp.zeros_like(qvel))
        metrics = state.metrics
        if stages is not None:
            stages = jnp.asarray(stages, dtype=bool)
            if stages.shape != (3,):
                raise ValueError(f"set_state: stages has shape {stages.shape}; expected (3,)")
            metrics = dict(metrics, stages=stages)
        obs = dict(state.obs, qpos=self.qpos_obs(qpos))
        return state.replace(data=data, obs=obs, metrics=metrics)

    def _physics_state(self, who: str, qpos, qvel, action):
        """(qpos [nq], qvel [nv] (default 0), ctrl) checked; the action defaults to holding qpos's arm pose."""
        nq, nv = self.mj_model.nq, self.mj_model.nv
        qpos = jnp.asarray(qpos, dtype=jnp.float32)
        if qpos.shape != (nq,):
            raise ValueError(f"{who}: qpos has shape {qpos.shape}; expected ({nq},)")
        qvel = jnp.zeros(nv, jnp.float32) if qvel is None else jnp.asarray(qvel, dtype=jnp.float32)
        if qvel.shape != (nv,):
            raise ValueError(f"{who}: qvel has shape {qvel.shape}; expected ({nv},)")
        return qpos, qvel, self.ctrl_from_action(self.qpos_obs(qpos) if action is None else action)

    def physics_step(self, data: mjx.Data, action: jax.Array) -> mjx.Data:
        """Apply `action` [14] and advance the physics by one control period (n_substeps MJX steps)."""
        return self._advance(data, action)[0]  # under jit the unused contact flags are dropped before lowering

    def _advance(self, data: mjx.Data, action: jax.Array):
        """physics_step, and bool [n_obj]: objects touching anything but the table in any substep (a
        brief touch can begin and end between two control steps)."""
        data = data.replace(ctrl=self.ctrl_from_action(action))

        def substep(carry, _):
            d, disturbed = carry
            d = mjx.step(self.mjx_model, d)
            # mjx.step's contacts are those of the position it starts from: over the substeps of
            # successive control steps, every position the physics passes through is read once.
            return (d, disturbed | self._disturbed_now(d)), None

        init = (data, jnp.zeros(len(self.object_names), bool))
        (data, disturbed), _ = jax.lax.scan(substep, init, None, length=self.n_substeps)
        return data, disturbed

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        """One control step: physics, observations, stage flags, reward, done."""
        data, disturbed_now = self._advance(state.data, action)
        touch = self.touch_matrix(data)
        query = self._query(data, touch)
        conditions, reward_i, carry = self.task.evaluate(query, state.info["task"], self.control_dt)
        stages = task_base.latch_stages(state.metrics["stages"], conditions)
        reward = reward_i.astype(jnp.float32)

        disturbed = state.info["disturbed"] | disturbed_now

        step = state.info["step"] + 1
        qpos_obs = self.qpos_obs(data.qpos)
        finite = jnp.isfinite(data.qpos).all() & jnp.isfinite(data.qvel).all()
        done = (step >= self.episode_length) | ~finite

        obs = dict(state.obs, qpos=qpos_obs)
        if self.render_enabled:
            obs["images"] = self._render(data, state.info["table_rgba"], hide_objects=False)
        metrics = {
            "stages": stages,
            "conditions": conditions,
            "reward": reward,
            "max_reward": jnp.maximum(state.metrics["max_reward"], reward),
            "success": stages[-1],
        }
        info = dict(state.info, step=step, disturbed=disturbed, task=carry)
        return EnvState(data=data, obs=obs, reward=reward, done=done, metrics=metrics, info=info)

    # --------------------------------------------------------------------------------------------
    # Contacts and rendering.

    def _contacts(self, data: mjx.Data):
        """(geom1, geom2, dist, any_by) of this environment's contacts (see warp_impl.contacts)."""
        if self.impl == "warp":
            return warp_impl.contacts(data)
        c = data._impl.contact
        return c.geom1, c.geom2, c.dist, task_base.any_by_key

    def touch_matrix(self, data: mjx.Data) -> jax.Array:
        """bool [G+1, G+1]: which contact groups (env.contact_groups.names, + "none") touch."""
        g1, g2, dist, any_by = self._contacts(data)
        return self.contact_groups.touch_matrix(g1, g2, dist, any_by=any_by)

    def _disturbed_now(self, data: mjx.Data) -> jax.Array:
        """bool [n_obj]: each object has a contact with anything but the table among `data`'s contacts."""
        g1, g2, dist, any_by = self._contacts(data)
        active = dist < task_base.TOUCH_TOLERANCE
        obj = jnp.asarray(self._object_of_geom)
        table = jnp.asarray(self._table_geom_mask)
        o1, o2 = obj[g1], obj[g2]
        n = len(self.object_names)  # key n collects "not an object"
        keys = jnp.concatenate([jnp.where(o1 < 0, n, o1), jnp.where(o2 < 0, n, o2)])
        values = jnp.concatenate([active & ~table[g2], active & ~table[g1]])
        return any_by(keys, values, n + 1)[:n]

    def _query(self, data: mjx.Data, touch: jax.Array) -> task_base.Query:
        pos = {n: data.xpos[b] for n, b in self.ids.object_body.items()}
        mat = {n: data.xmat[b] for n, b in self.ids.object_body.items()}
        return task_base.Query(self.contact_groups, touch, pos, mat)

    def geom_rgba(self, table_rgba: jax.Array) -> jax.Array:
        """Model geom colours [ngeom, 4] with the table geoms recoloured."""
        return jnp.asarray(self._geom_rgba).at[self.ids.table_geoms].set(table_rgba)

    def _render(self, data: mjx.Data, table_rgba: jax.Array, hide_objects: bool) -> dict:
        hidden = jnp.asarray(self._object_mask) if hide_objects else None
        rgb, _ = self._renderer.render(data, geom_rgba=self.geom_rgba(table_rgba), hidden=hidden)
        return {c: rgb[i] for i, c in enumerate(self.camera_names)}

    def _occlude(self, key: jax.Array, images: dict) -> dict:
        """Black out a random square (area fraction ~ U[lo, hi]) of each image (u8 [H, W, 3])."""
        keys = jax.random.split(key, len(images))
        return {cam: square_occlusion(img, k, *self.bg_occlusion) for k, (cam, img) in zip(keys, images.items())}


def make(task: str, **overrides: Any) -> Env:
    """The environment of `task` (one of envs.TASKS) with keyword overrides (see Env)."""
    return Env(task, **overrides)


def attempt_key(seed: int, attempt: int) -> jax.Array:
    """The reset key of attempt `attempt` of the episode sequence of `seed` (a typed PRNG key): the
    recorder's demonstrations and the evaluator's recorder-seed episodes both start from these."""
    return jax.random.fold_in(jax.random.key(int(seed)), int(attempt))


def attempt_keys(seed: int, start: int, n: int) -> jax.Array:
    """[n] keys: attempt_key(seed, a) for a in start .. start + n - 1."""
    base = jax.random.key(int(seed))
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(start, start + n, dtype=jnp.uint32))
