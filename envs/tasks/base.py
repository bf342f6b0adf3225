"""What every task shares: object specs, jittable spawn sampling, contact queries, stage latching.

A task gives `objects_xml(physics)` (free bodies on the table), `spawn(key)` (object positions
[n_objects, 3], no interpenetration) and `evaluate(query, carry)` (this step's conditions for the
three stages, ACT's 0-4 reward, the updated counters); the env latches the stages (`latch_stages`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs import scene

# Contacts whose signed distance is below this count as touching. MJX activates a contact row when
# dist < margin (0 here); resting soft contacts sit a fraction of a millimetre inside. 1 mm of slack
# keeps a firm grasp from flickering between touching and not touching from one step to the next.
TOUCH_TOLERANCE = 1e-3
# A cube counts as upright when some face normal is within this angle of world z (paper: 10 degrees).
MAX_TILT_DEG = 10.0
# Placement tolerance of the paper's success rule: final object within 2 cm of its target.
MAX_PLACEMENT_ERROR = 0.02
# Conditions that must persist (a hold, a placement) must do so for this long (seconds).
HOLD_SECONDS = 0.25

PAD_GROUPS = ("left/left_pad", "left/right_pad", "right/left_pad", "right/right_pad")


@dataclasses.dataclass(frozen=True)
class GeomSpec:
    """One geom of an object: MJCF shape attributes and collision class: "object" (touches pads,
    table, objects), "peg" (an object geom that also touches pins) or "pin" (touches pegs only)."""

    name: str
    shape: str
    collision: str = "object"
    rgba: tuple[float, float, float, float] | None = None

    def xml(self, physics: scene.Physics, rgba: str, density: float) -> str:
        if self.collision == "pin":
            collide = (
                f'contype="{scene.PIN_BIT}" conaffinity="{scene.PIN_BIT}" condim="4" '
                f'friction="{scene.fmt(physics.object_friction)}"'
            )
        elif self.collision in ("object", "peg"):
            collide = scene.object_geom_attrs(physics, pin=self.collision == "peg")
        else:
            raise ValueError(f"geom {self.name!r}: unknown collision class {self.collision!r}")
        colour = scene.fmt(self.rgba) if self.rgba is not None else rgba
        return f'<geom name="{self.name}" {self.shape} {collide} density="{density:.6g}" rgba="{colour}"/>'


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """A free rigid object of a task: body (and contact group) name, geoms, spawn ranges of the body
    origin (world, metres), resting height z, xy half-extents `footprint` (spawns do not overlap) and
    a colour name in scene.RGBA."""

    name: str
    geoms: tuple[GeomSpec, ...]
    x_range: tuple[float, float]
    y_range: tuple[float, float]
    z: float
    footprint: tuple[float, float]
    rgba: str
    density: float = 600.0

    def xml(self, physics: scene.Physics) -> str:
        x = sum(self.x_range) / 2
        y = sum(self.y_range) / 2
        lines = [f'<body name="{self.name}" pos="{x:.6g} {y:.6g} {self.z:.6g}">', f'  <freejoint name="{self.name}"/>']
        rgba = scene.fmt(scene.RGBA[self.rgba])
        for g in self.geoms:
            lines.append("  " + g.xml(physics, rgba, self.density))
        lines.append("</body>")
        return "\n    ".join(lines)


def box_geom(size: Sequence[float], pos: Sequence[float] = (0.0, 0.0, 0.0)) -> str:
    return f'type="box" size="{scene.fmt(size)}" pos="{scene.fmt(pos)}"'


# ------------------------------------------------------------------------------------------------
# Spawning.


def spawn_boxes(objects: Sequence[ObjectSpec]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The spawn ranges' lows [N, 2] and highs [N, 2] and the footprints [N, 2] of `objects`."""
    lows = np.array([[o.x_range[0], o.y_range[0]] for o in objects])
    highs = np.array([[o.x_range[1], o.y_range[1]] for o in objects])
    return lows, highs, np.array([o.footprint for o in objects])


def sample_separated(key: jax.Array, lows: np.ndarray, highs: np.ndarray, footprints: np.ndarray,
                     gap: float = 0.005, candidates: int = 32) -> jax.Array:
    """Uniform xy positions [N, 2] in boxes [lows, highs] whose footprints do not overlap.

    Jittable rejection sampling: the first of `candidates` layouts whose half-extents `footprints`
    [N, 2] are pairwise separated by `gap` along x or y (exactly uniform over valid layouts; the
    chance that none is valid is bounded by `check_spawn_budget`, and then the first is returned).
    """
    lows, highs, footprints = (np.asarray(v, dtype=np.float32) for v in (lows, highs, footprints))
    n = lows.shape[0]
    u = jax.random.uniform(key, (candidates, n, 2), dtype=jnp.float32)
    xy = lows + u * (highs - lows)  # [K, N, 2]
    if n == 1:
        return xy[0]
    valid = _layout_valid(xy, footprints, gap)  # [K]
    first = jnp.argmax(valid)
    return jnp.where(valid.any(), xy[first], xy[0])


def _layout_valid(xy: jax.Array, footprints: np.ndarray, gap: float) -> jax.Array:
    """[K] whether each layout xy [K, N, 2] has pairwise separated footprints [N, 2]."""
    n = footprints.shape[0]
    i, j = np.triu_indices(n, k=1)
    d = jnp.abs(xy[:, i, :] - xy[:, j, :])  # [K, P, 2]
    need = footprints[i] + footprints[j] + gap  # [P, 2]
    separated = (d >= need).any(axis=-1)  # [K, P]
    return separated.all(axis=-1)


def check_spawn_budget(objects: Sequence[ObjectSpec], gap: float, candidates: int, draws: int = 20000) -> float:
    """Monte-Carlo estimate of P(no valid layout in `candidates` draws); raises if not negligible."""
    if len(objects) < 2:
        return 0.0
    lows, highs, fp = spawn_boxes(objects)
    xy = lows + np.random.default_rng(0).uniform(size=(draws, len(objects), 2)) * (highs - lows)
    p_valid = float(np.asarray(_layout_valid(jnp.asarray(xy), fp, gap)).mean())
    if p_valid == 0.0:
        names = [o.name for o in objects]
        raise ValueError(f"spawn ranges of {names} never give a non-overlapping layout")
    p_fail = (1.0 - p_valid) ** candidates
    if p_fail > 1e-9:
        raise ValueError(
            f"spawn budget of {candidates} candidates fails with probability {p_fail:.2e} "
            f"(one draw is valid with probability {p_valid:.3f}); raise the candidate count"
        )
    return p_fail


# ------------------------------------------------------------------------------------------------
# Contact queries.


@dataclasses.dataclass(frozen=True)
class ContactGroups:
    """Static map from geoms to named contact groups: group_of_geom int32 [ngeom] (len(names): "none")."""

    names: tuple[str, ...]
    group_of_geom: np.ndarray

    @classmethod
    def build(cls, model: mujoco.MjModel, groups: Mapping[str, Sequence[str]]) -> "ContactGroups":
        names = tuple(groups)
        gog = np.full(model.ngeom, len(names), dtype=np.int32)
        for gi, (gname, geoms) in enumerate(groups.items()):
            for geom in geoms:
                gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, geom)
                if gid < 0:
                    raise ValueError(f"contact group {gname!r}: geom {geom!r} is not in the model")
                if gog[gid] != len(names):
                    raise ValueError(f"geom {geom!r} is in two contact groups ({names[gog[gid]]!r}, {gname!r})")
                gog[gid] = gi
        return cls(names, gog)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"unknown contact group {name!r}; known: {self.names}") from None

    def touch_matrix(self, contact_geom1, contact_geom2, contact_dist, tol: float = TOUCH_TOLERANCE, any_by=None):
        """bool [G+1, G+1] symmetric: whether groups a and b have a contact with dist < tol; `any_by`
        reduces per-contact flags per key (default ``any_by_key``; see envs/warp_impl.py)."""
        g = len(self.names) + 1
        gog = jnp.asarray(self.group_of_geom)
        key = gog[contact_geom1] * g + gog[contact_geom2]
        t = (any_by or any_by_key)(key, contact_dist < tol, g * g).reshape(g, g)
        return t | t.T


def any_by_key(keys: jax.Array, values: jax.Array, size: int) -> jax.Array:
    """bool [size]: out[k] = any(values[i] for i with keys[i] == k)."""
    return jnp.zeros(size, bool).at[keys].max(values)


@dataclasses.dataclass(frozen=True)
class Query:
    """What task rules read each step: touch_matrix bool [G+1, G+1], pos {object: [3]}, mat {object: [3, 3]}."""

    groups: ContactGroups
    touch_matrix: jax.Array
    pos: Mapping[str, jax.Array]
    mat: Mapping[str, jax.Array]

    def touch(self, a: str | Sequence[str], b: str | Sequence[str]) -> jax.Array:
        """Whether any group of `a` touches any group of `b` (bool scalar)."""
        a = [a] if isinstance(a, str) else list(a)
        b = [b] if isinstance(b, str) else list(b)
        ia = np.array([self.groups.index(x) for x in a])
        ib = np.array([self.groups.index(x) for x in b])
        return self.touch_matrix[np.ix_(ia, ib)].any()

    def gripper_touch(self, arm: str, obj: str) -> jax.Array:
        return self.touch([f"{arm}/left_pad", f"{arm}/right_pad"], obj)

    def gripper_grasp(self, arm: str, obj: str) -> jax.Array:
        """Both pads of `arm`'s gripper touch `obj` (the object is pinched)."""
        return self.touch(f"{arm}/left_pad", obj) & self.touch(f"{arm}/right_pad", obj)


def tilt_deg(mat: jax.Array) -> jax.Array:
    """Angle (degrees) between world z and the closest of a box's face normals (+-x, +-y, +-z)."""
    return jnp.degrees(jnp.arccos(jnp.clip(jnp.abs(mat[2, :]).max(), 0.0, 1.0)))


def axis_angle_deg(u: jax.Array, v: jax.Array) -> jax.Array:
    """Angle (degrees) between two lines with unit directions u and v (sign-free)."""
    return jnp.degrees(jnp.arccos(jnp.clip(jnp.abs(jnp.dot(u, v)), 0.0, 1.0)))


def hold_steps(control_dt: float) -> int:
    return max(1, int(math.ceil(HOLD_SECONDS / control_dt - 1e-9)))


def count_while(counter: jax.Array, condition: jax.Array) -> jax.Array:
    """Consecutive-steps counter: +1 while `condition`, reset to 0 otherwise."""
    return jnp.where(condition, counter + 1, 0).astype(jnp.int32)


def latch_stages(stages: jax.Array, conditions: jax.Array) -> jax.Array:
    """Cumulative, nested stages: stage k is reached once its condition holds at a step where
    stage k-1 is reached (at that step or before). stages, conditions: bool [S]."""
    out = []
    prev = jnp.array(True)
    for k in range(stages.shape[0]):
        reached = stages[k] | (prev & conditions[k])
        out.append(reached)
        prev = reached
    return jnp.stack(out)


def act_reward(levels: Sequence[jax.Array]) -> jax.Array:
    """ACT-style reward (int32): the last k (1-based) of the 4 bool `levels` that holds now, else 0."""
    r = jnp.int32(0)
    for k, cond in enumerate(levels, start=1):
        r = jnp.where(cond, jnp.int32(k), r)
    return r


class Task:
    """Base class of the four tasks; subclasses fill the class attributes and `evaluate`."""

    name: str = ""
    stage_names: tuple[str, str, str] = ("", "", "")
    episode_seconds: float = 8.0
    objects: tuple[ObjectSpec, ...] = ()
    spawn_gap: float = 0.005
    spawn_candidates: int = 32

    def __init__(self):
        check_spawn_budget(self.objects, self.spawn_gap, self.spawn_candidates)

    @property
    def object_names(self) -> tuple[str, ...]:
        return tuple(o.name for o in self.objects)

    def objects_xml(self, physics: scene.Physics) -> str:
        return "\n    ".join(o.xml(physics) for o in self.objects)

    def contact_groups(self) -> dict[str, tuple[str, ...]]:
        """Contact groups: each pad, the table, and each object (all of its geoms)."""
        groups = {p: (p,) for p in PAD_GROUPS}
        groups["table"] = ("table",)
        for o in self.objects:
            # Pins are their own group (an insertion target), not part of their body's group.
            groups[o.name] = tuple(g.name for g in o.geoms if g.collision != "pin")
            for g in o.geoms:
                if g.collision == "pin":
                    groups[g.name] = (g.name,)
        return groups

    def spawn(self, key: jax.Array) -> jax.Array:
        """Object positions [n_objects, 3] (identity orientations), resting on the table."""
        xy = sample_separated(key, *spawn_boxes(self.objects), self.spawn_gap, self.spawn_candidates)
        z = jnp.array([o.z for o in self.objects], dtype=jnp.float32)[:, None]
        return jnp.concatenate([xy, z], axis=-1)

    def init_carry(self) -> dict[str, jax.Array]:
        return {}

    def evaluate(self, q: Query, carry: dict, control_dt: float) -> tuple[jax.Array, jax.Array, dict]:
        """-> (conditions bool [3], ACT reward int32 in 0..4, new carry)."""
        raise NotImplementedError
