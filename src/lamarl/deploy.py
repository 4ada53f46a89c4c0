"""What a real robot runs: its own observation from its own sensing, and the exported policy's action.

No torch here: numpy and onnxruntime only (``pip install onnxruntime``), so the runtime fits a robot's
computer. :class:`RobotRuntime` reads the settings the policy was trained with from the ONNX file's
metadata (``lamarl export`` writes them) and builds the observation exactly as the simulator does
(:meth:`lamarl.tasks.assembly.AssemblyTask.observation`), from what one robot knows:

* its own position and velocity (world frame, m and m/s: e.g. from motion capture or odometry);
* the positions and velocities of the robots it can perceive (any number; those beyond ``r_sense`` are
  ignored as the simulator ignores them, and those within ``r_sense + r_avoid`` decide which cells are
  occupied);
* the target shape: the world positions of its cells, in a fixed order, and the cell side ``l_cell``.

The ``official`` layout (the shipped policy's) is deterministic. The ``paper`` layout lists the free cells
in a random order (a random subset when there are more than ``n_hc``); the runtime draws it with its own
generator, as the simulator draws it with the task's.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np


class DeployError(ValueError):
    """The ONNX file or the sensed data does not fit the runtime."""


class RobotRuntime:
    """``RobotRuntime("policy.onnx").act(...)`` -> the robot's force in [-s, s]² (N; s = the policy's
    ``action_scale`` metadata, 1 unless it was trained with a smaller range)."""

    def __init__(self, onnx_path: str | Path, *, seed: int = 0) -> None:
        try:
            import onnxruntime
        except ImportError:
            raise DeployError("the robot runtime needs onnxruntime: pip install onnxruntime") from None
        try:
            self.session = onnxruntime.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime's own errors: a missing, truncated or foreign file
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise DeployError(f"{onnx_path} is not a readable ONNX model ({first})") from None
        meta = self.session.get_modelmeta().custom_metadata_map
        missing = [k for k in ("obs_layout", "r_avoid", "r_sense", "n_hn", "n_hc", "obs_dim") if k not in meta]
        if missing:
            raise DeployError(f"{onnx_path} lacks the metadata {missing}: export it with 'lamarl export'")
        self.metadata = {k: json.loads(v) for k, v in meta.items()}
        m = self.metadata
        self.layout: str = m["obs_layout"]
        self.r_avoid, self.r_sense = float(m["r_avoid"]), float(m["r_sense"])
        self.n_hn, self.n_hc, self.obs_dim = int(m["n_hn"]), int(m["n_hc"]), int(m["obs_dim"])
        self._rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------ observation
    def observation(
        self,
        position,
        velocity,
        others_position,
        others_velocity,
        cells,
        l_cell: float,
    ) -> np.ndarray:
        """The ``obs_dim`` observation vector (float32). ``others_*``: ``[M, 2]`` (M >= 0) world positions
        and velocities of the other robots perceived; ``cells``: ``[C, 2]`` world positions of the target's
        cells in their fixed order."""
        p = _vector(position, "position")
        v = _vector(velocity, "velocity")
        op, ov = _points(others_position, "others_position"), _points(others_velocity, "others_velocity")
        cells = _points(cells, "cells")
        if len(op) != len(ov):
            raise DeployError(f"{len(op)} neighbour positions but {len(ov)} velocities")
        if len(cells) == 0:
            raise DeployError("the target has no cells")
        # neighbours: the n_hn nearest within r_sense, nearest first
        d = np.sqrt(((op - p) ** 2).sum(-1)) if len(op) else np.zeros(0)
        order = np.argsort(d, kind="stable")[: self.n_hn]
        near = order[d[order] < self.r_sense]
        neighbours = np.zeros((self.n_hn, 4))
        neighbours[: len(near), :2] = op[near] - p
        neighbours[: len(near), 2:] = ov[near] - v
        # target: the nearest cell, unless the robot is inside the shape
        dc = np.sqrt(((cells - p) ** 2).sum(-1))
        nearest = int(np.argmin(dc))
        inside = dc[nearest] < (math.sqrt(2.0) / 2.0) * l_cell
        target = np.zeros(2) if inside else cells[nearest] - p
        # cells: sensed ones, not occupied by any robot (this one included)
        everyone = np.vstack([p[None, :], op]) if len(op) else p[None, :]
        occupied = (np.sqrt(((cells[:, None, :] - everyone[None, :, :]) ** 2).sum(-1)) < self.r_avoid).any(1)
        sensed = dc < self.r_sense
        listed = sensed & ~occupied
        if self.layout == "official" and not inside:  # outside the shape the authors list occupied cells too
            listed = sensed
        ids = self._pick(np.flatnonzero(listed))
        cell_part = np.zeros((self.n_hc, 2))
        cell_part[: len(ids)] = cells[ids] - p
        parts = [p, v, neighbours.reshape(-1), target]
        if self.layout == "official":
            parts.append(np.zeros(2) if inside else -v)
        parts.append(cell_part.reshape(-1))
        obs = np.concatenate(parts).astype(np.float32)
        if obs.shape[0] != self.obs_dim:
            raise DeployError(f"built {obs.shape[0]} numbers, the policy takes {self.obs_dim}")
        return obs

    def _pick(self, valid: np.ndarray) -> np.ndarray:
        """The listed cells among ``valid`` (indices in order). Official: all of them in index order, or the
        authors' evenly spaced ranks when more than ``n_hc``. Paper: as the simulator, a random key per cell
        and the ``n_hc`` highest keys, highest first (so the order is random too)."""
        n, m = len(valid), self.n_hc
        if self.layout != "official":
            keys = self._rng.random(n)
            return valid[np.argsort(-keys, kind="stable")[:m]]
        if n <= m:
            return valid
        # float32, as the simulator computes them: the rounding of k (n - 1) / (m - 1) depends on it
        step = np.float32(n - 1) / np.float32(max(m - 1, 1))
        ranks = np.round(np.arange(m, dtype=np.float32) * step).astype(int)
        return valid[ranks]

    # ------------------------------------------------------------------ action
    def act(self, position, velocity, others_position, others_velocity, cells, l_cell: float) -> np.ndarray:
        """The robot's force ``[2]`` from its own sensing (see :meth:`observation`)."""
        obs = self.observation(position, velocity, others_position, others_velocity, cells, l_cell)
        return self.act_batch(obs[None, :])[0]

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        """Actions ``[R, 2]`` of ``R`` observations (a simulator, or a base station serving several robots)."""
        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise DeployError(f"observations must be [robots, {self.obs_dim}], got {list(obs.shape)}")
        return self.session.run(["action"], {"obs": obs})[0]


def _vector(value, name: str) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64).reshape(-1)
    if a.shape != (2,) or not np.isfinite(a).all():
        raise DeployError(f"{name} must be 2 finite numbers, got {value!r}")
    return a


def _points(value, name: str) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if a.size == 0:
        return np.zeros((0, 2))
    if a.ndim != 2 or a.shape[1] != 2 or not np.isfinite(a).all():
        raise DeployError(f"{name} must be [M, 2] finite numbers, got shape {list(a.shape)}")
    return a
