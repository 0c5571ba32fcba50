"""MuJoCo C physics for a batch of environments: one ``MjData`` per environment, stepped on a pool of threads.

The environments keep one definition (`envs.core.Env`): the action's mocap target and finger controls, the
observations, predicates, rewards and experts are JAX functions of an ``mjx.Data``. This module is the other
engine for the physics call between them. It steps every environment's ``MjData`` with ``mj_step`` (which
releases the GIL, so the threads run in parallel) and hands back, as float32/int32 NumPy arrays with MJX's
shapes, exactly the ``mjx.Data`` fields that those JAX functions read (`LIVE_FIELDS`, `CAMERA_FIELDS`,
`CONTACT_FIELDS`); `with_live_fields` writes them into an ``mjx.Data``. Every other field of that ``mjx.Data``
stays what it was at reset: under C physics it is not the physics state (``tests/test_physics_c.py`` checks
that the JAX functions read nothing else).

Timing matches `mjx.step`: ``mj_step`` runs the forward pass (kinematics, contacts) and then integrates, so the
positions and contacts read after a step are those the last physics step started from, as in MJX.

Why not ``mujoco.rollout``: it returns the integration state of every step but neither the kinematics nor the
contacts, which the predicates and cameras need; recomputing them costs a forward pass per environment and
control step (``bench/rollouts.py`` times both).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from typing import Self

import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs.core import MAX_SPEED

# The fields of ``mjx.Data`` that the JAX side reads (robot.apply_action, robot.proprioception,
# Env.object_state, predicates.goal_holds, the expert's primitives), with where each lives in ``MjData``.
LIVE_FIELDS = ("qpos", "qvel", "ctrl", "mocap_pos", "mocap_quat", "xpos", "xquat", "xmat")
# Read only by the cameras (envs.camera.render): copied only when the environment renders.
CAMERA_FIELDS = ("geom_xpos", "geom_xmat", "cam_xpos", "cam_xmat")
# ``data._impl.contact`` fields that predicates.bodies_in_contact reads (``geom1``/``geom2`` mirror ``geom``).
CONTACT_FIELDS = ("geom", "geom1", "geom2", "dist")
# The distance of an unused contact slot: far above predicates.TOUCH_DISTANCE, so it never touches.
NO_CONTACT_DISTANCE = 1e10
_DIVERGENCE_WARNINGS = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                        mujoco.mjtWarning.mjWARN_BADQACC)


def default_threads() -> int:
    """One thread per CPU core this process may run on."""
    return len(os.sched_getaffinity(0))


class BatchPhysics:
    """``num_envs`` environments' physics in MuJoCo C.

    ``arrays``: the live fields of every environment, ``{field: (num_envs, ...)}`` with MJX's shapes and dtypes
    (contacts as ``contact_slots`` rows: the touching ones first, nearest first, the rest at
    ``NO_CONTACT_DISTANCE``). `load` and `step` replace the dict (the previous one is never written again, so
    it may be handed to JAX without a copy).
    """

    def __init__(self, model: mujoco.MjModel, num_envs: int, contact_slots: int, cameras: bool,
                 threads: int | None = None):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.threads = default_threads() if threads is None else threads
        if self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")
        self.model = model
        self.num_envs = num_envs
        self.contact_slots = contact_slots
        self.fields = LIVE_FIELDS + (CAMERA_FIELDS if cameras else ())
        self.datas = [mujoco.MjData(model) for _ in range(num_envs)]
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None
        self.arrays = self._empty_arrays()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _empty_arrays(self) -> dict[str, np.ndarray]:
        shapes = {"xmat": (self.model.nbody, 3, 3), "geom_xmat": (self.model.ngeom, 3, 3),
                  "cam_xmat": (self.model.ncam, 3, 3)}
        data = self.datas[0]
        arrays = {name: np.zeros((self.num_envs, *shapes.get(name, getattr(data, name).shape)), np.float32)
                  for name in self.fields}
        arrays["contact_geom"] = np.zeros((self.num_envs, self.contact_slots, 2), np.int32)
        arrays["contact_dist"] = np.full((self.num_envs, self.contact_slots), NO_CONTACT_DISTANCE, np.float32)
        return arrays

    def load(self, qpos: np.ndarray, qvel: np.ndarray, mocap_pos: np.ndarray, mocap_quat: np.ndarray,
             ctrl: np.ndarray) -> None:
        """Sets every environment's state ((num_envs, nq), (num_envs, nv), (num_envs, nmocap, 3|4),
        (num_envs, nu)), clears its solver warm start, and runs the forward pass (as ``mjx.forward`` at reset)."""
        arrays = self._empty_arrays()
        for index, data in enumerate(self.datas):
            mujoco.mj_resetData(self.model, data)
            data.qpos[:], data.qvel[:] = qpos[index], qvel[index]
            data.mocap_pos[:], data.mocap_quat[:], data.ctrl[:] = mocap_pos[index], mocap_quat[index], ctrl[index]
            mujoco.mj_forward(self.model, data)
            self._copy_out(index, data, arrays)
        self.arrays = arrays

    def step(self, mocap_pos: np.ndarray, mocap_quat: np.ndarray, ctrl: np.ndarray, active: np.ndarray,
             substeps: int) -> tuple[np.ndarray, np.ndarray]:
        """One control step of the ``active`` (num_envs,) environments with these mocap targets and controls:
        ``substeps`` physics steps each. Inactive environments are not stepped and keep their arrays.

        Returns ``max_speed`` (num_envs,) float32, the largest |qvel| component after any physics step (inf if one
        was not finite; 0 where inactive), and ``physics_error`` (num_envs,) bool: the step diverged (a speed
        above ``MAX_SPEED``, a non-finite value, or MuJoCo's own bad-state warnings, after which it resets the
        data). A diverged environment keeps its previous arrays, as `envs.core.Env.step` keeps the last good
        state; its episode ends, so it is never stepped again.
        """
        arrays = {name: values.copy() for name, values in self.arrays.items()}
        max_speed = np.zeros(self.num_envs, np.float32)
        physics_error = np.zeros(self.num_envs, bool)
        indices = np.flatnonzero(active)
        shares = [indices[thread::self.threads] for thread in range(self.threads)]

        def advance(share: np.ndarray) -> None:
            for index in share:
                speed, error = self._advance(self.datas[index], mocap_pos[index], mocap_quat[index], ctrl[index],
                                             substeps)
                max_speed[index], physics_error[index] = speed, error
                if not error:
                    self._copy_out(index, self.datas[index], arrays)

        if self._pool is None:
            advance(indices)
        else:
            list(self._pool.map(advance, [share for share in shares if share.size]))
        self.arrays = arrays
        return max_speed, physics_error

    def _advance(self, data: mujoco.MjData, mocap_pos: np.ndarray, mocap_quat: np.ndarray, ctrl: np.ndarray,
                 substeps: int) -> tuple[float, bool]:
        data.mocap_pos[:], data.mocap_quat[:], data.ctrl[:] = mocap_pos, mocap_quat, ctrl
        warnings_before = sum(data.warning[kind].number for kind in _DIVERGENCE_WARNINGS)
        speed = 0.0
        qvel = data.qvel
        for _ in range(substeps):
            mujoco.mj_step(self.model, data)
            speed = max(speed, qvel.max(), -qvel.min())  # NaN compares False: caught by the finiteness check
        finite = bool(np.isfinite(speed)) and bool(np.isfinite(data.qpos).all())
        warned = sum(data.warning[kind].number for kind in _DIVERGENCE_WARNINGS) > warnings_before
        speed = speed if finite else np.inf
        return speed, (not finite) or warned or not speed <= MAX_SPEED

    def _copy_out(self, index: int, data: mujoco.MjData, arrays: dict[str, np.ndarray]) -> None:
        for name in self.fields:
            arrays[name][index] = getattr(data, name).reshape(arrays[name].shape[1:])
        count = data.ncon
        arrays["contact_dist"][index] = NO_CONTACT_DISTANCE
        arrays["contact_geom"][index] = 0
        if count:
            contact = data.contact
            dist = contact.dist
            # More contacts than slots: keep the most penetrating ones, as MJX keeps its budget's.
            keep = np.argsort(dist, kind="stable")[:self.contact_slots] if count > self.contact_slots else slice(None)
            kept = dist[keep]
            arrays["contact_dist"][index, :kept.size] = kept
            arrays["contact_geom"][index, :kept.size] = contact.geom[keep]


def with_live_fields(data: mjx.Data, arrays: dict) -> mjx.Data:
    """``data`` (an ``mjx.Data``, any leading batch axes) with the live fields of `BatchPhysics.arrays`."""
    fields = {name: jnp.asarray(arrays[name]) for name in LIVE_FIELDS + CAMERA_FIELDS if name in arrays}
    geom, dist = jnp.asarray(arrays["contact_geom"]), jnp.asarray(arrays["contact_dist"])
    contact = data._impl.contact.replace(geom=geom, geom1=geom[..., 0], geom2=geom[..., 1], dist=dist)
    return data.replace(_impl=data._impl.replace(contact=contact), **fields)
