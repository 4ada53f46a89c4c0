"""The basic APIs that generated functions call, in two execution modes, and their prompt rendering.

One source of truth: the API docstrings and signatures below are what the LLM sees
(:func:`render_api_section`), so documentation and behaviour cannot drift apart.

The APIs read a :class:`Snapshot`, a plain-numpy copy of what the robots sense. A snapshot is
picklable and torch-free, so the same code runs in the sandbox's child process (on sampled states) and
in-process at training time.

* ``mode="robot"`` (the paper's form): functions ``robot_policy(robot_id)`` and ``compute_reward(robot_id)``
  call per-robot APIs; they are executed for every robot of every env.
* ``mode="batched"`` (ours, for speed): the same APIs without ``robot_id`` return arrays for all robots of
  all envs at once, ``[n_envs, n_robots, ...]`` plus boolean masks for padded neighbours and cells;
  ``robot_policy()`` returns ``[n_envs, n_robots, 2]`` and ``compute_reward()`` ``[n_envs, n_robots]``.
"""

from __future__ import annotations

import inspect
import itertools
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Literal

import numpy as np

if TYPE_CHECKING:  # the snapshot side stays torch-free: the sandbox's child imports this module
    from lamarl.tasks.base import Task

Mode = Literal["robot", "batched"]
MODES: tuple[Mode, ...] = ("robot", "batched")
CONSTANTS_DOC = {
    "r_avoid": "collision radius (m): two robots collide when closer than 2 * r_avoid; "
    "a cell is occupied when a robot is within r_avoid of its centre",
    "r_sense": "sensing radius (m): neighbours and cells within it are perceived",
    "l_cell": "side length of a target-region cell (m)",
    "n_robots": "number of robots in the swarm",
}


@dataclass
class Snapshot:
    """What the robots sense in one state of ``E`` envs with ``N`` robots (numpy, float64).

    ``target_cell`` is the nearest cell centre for a robot outside the target region and the robot's
    own position inside it (as in the authors' environment), so ``target - p`` is zero inside.
    """

    position: np.ndarray  # [E, N, 2]
    velocity: np.ndarray  # [E, N, 2]
    neighbor_ids: np.ndarray  # [E, N, K] int64, nearest first, -1 padded
    neighbor_mask: np.ndarray  # [E, N, K] bool
    target_cell: np.ndarray  # [E, N, 2]
    in_region: np.ndarray  # [E, N] bool
    cell_pos: np.ndarray  # [E, N, M, 2] unoccupied sensed cells (0 where padded)
    cell_mask: np.ndarray  # [E, N, M] bool
    l_cell: np.ndarray  # [E]
    r_avoid: float
    r_sense: float
    reward_r_avoid: float | None = None  # the r_avoid the reward is given, where it differs from the prior's

    @property
    def n_envs(self) -> int:
        return int(self.position.shape[0])

    @property
    def n_robots(self) -> int:
        return int(self.position.shape[1])

    def select(self, env_index: np.ndarray | list[int]) -> Snapshot:
        """The same snapshot restricted to some envs."""
        idx = np.asarray(env_index)
        values = {}
        for f in fields(self):
            v = getattr(self, f.name)
            values[f.name] = v[idx] if isinstance(v, np.ndarray) else v
        return Snapshot(**values)

    @staticmethod
    def concat(snapshots: list[Snapshot]) -> Snapshot:
        """Stack snapshots with equal N, K, M along the env axis (a battery of states)."""
        first = snapshots[0]
        values = {}
        for f in fields(first):
            v = getattr(first, f.name)
            values[f.name] = np.concatenate([getattr(s, f.name) for s in snapshots]) if isinstance(v, np.ndarray) else v
        return Snapshot(**values)


def snapshot_from_task(task: Task) -> Snapshot:
    """Copy what the task's state view shows the robots into a :class:`Snapshot`.

    The cells are the *unoccupied* sensed ones (``free_cell_*``), whatever the observation layout lists."""
    state = task.state
    p = state.perception
    pos = state.position.double()
    target = pos.where(p.in_region.unsqueeze(-1), p.target_cell.double())
    to_np = lambda t: t.detach().cpu().numpy()
    return Snapshot(
        position=to_np(pos),
        velocity=to_np(state.velocity.double()),
        neighbor_ids=to_np(p.neighbor_ids.long()),
        neighbor_mask=to_np(p.neighbor_mask),
        target_cell=to_np(target),
        in_region=to_np(p.in_region),
        cell_pos=to_np(p.free_cell_pos.double()),
        cell_mask=to_np(p.free_cell_mask),
        l_cell=to_np(state.l_cell.double()),
        r_avoid=float(state.function_r_avoid),
        r_sense=float(state.r_sense),
        reward_r_avoid=None if state.reward_r_avoid is None else float(state.reward_r_avoid),
    )


class RobotAPI:
    """Per-robot APIs (the paper's form), bound to one env of a snapshot.

    A robot-mode function calls them several times for each of the ``E * N`` robots of a step, so
    :meth:`bind` splits the env's arrays into per-robot rows and neighbour lists once, and a call is an index
    and a copy (the copy keeps the snapshot, and every later call, safe from changes to what it returns)."""

    def __init__(self, snapshot: Snapshot, env: int = 0) -> None:
        self._s = snapshot
        self._n = snapshot.n_robots
        self._env: int | None = None
        self.bind(env)

    def bind(self, env: int) -> None:
        if env == self._env:
            return
        s, self._env = self._s, env
        self._position, self._velocity = list(s.position[env]), list(s.velocity[env])
        self._target_cell = list(s.target_cell[env])
        self._in_region = s.in_region[env].tolist()
        ids, mask = s.neighbor_ids[env].tolist(), s.neighbor_mask[env].tolist()
        self._neighbors = [[j for j, ok in zip(row, row_mask) if ok] for row, row_mask in zip(ids, mask)]
        self._cell_pos, self._cell_mask = s.cell_pos[env], s.cell_mask[env]
        self._cells: np.ndarray | None = None  # every robot's cells in one array, packed on first use
        self._cell_bounds: list[int] = []

    def _robot(self, robot_id) -> int:
        i = int(robot_id)
        if not 0 <= i < self._n:
            raise IndexError(f"robot_id {robot_id} out of range 0..{self._n - 1}")
        return i

    def get_neighbor_id_list(self, robot_id: int) -> list[int]:
        """Ids of the robot's neighbours (at most n_hn = 6 robots within r_sense), nearest first."""
        return list(self._neighbors[self._robot(robot_id)])

    def get_robot_position_and_velocity(self, robot_id: int) -> tuple[np.ndarray, np.ndarray]:
        """Position (m) and velocity (m/s) of a robot, each a numpy array of shape (2,).

        Any robot id may be asked, typically the robot itself and its neighbours."""
        i = self._robot(robot_id)
        return self._position[i].copy(), self._velocity[i].copy()

    def get_target_cell_position(self, robot_id: int) -> np.ndarray:
        """Position (2,) of the robot's target cell: the nearest cell of the target region while the robot
        is outside it, and the robot's own position once it is inside."""
        return self._target_cell[self._robot(robot_id)].copy()

    def is_within_target_region(self, robot_id: int) -> bool:
        """True when the robot is inside the target region (within half a cell diagonal of a cell centre)."""
        return self._in_region[self._robot(robot_id)]

    def get_unoccupied_cells_position(self, robot_id: int) -> np.ndarray:
        """Positions (k, 2) of the unoccupied target cells the robot senses within r_sense (at most
        n_hc = 80; a cell is occupied when some robot is within r_avoid of its centre). k may be 0."""
        i = self._robot(robot_id)
        if self._cells is None:  # robot i's cells are rows bounds[i]:bounds[i + 1], in the snapshot's order
            self._cells = self._cell_pos[self._cell_mask]
            self._cell_bounds = [0, *itertools.accumulate(np.count_nonzero(self._cell_mask, axis=-1).tolist())]
        return self._cells[self._cell_bounds[i] : self._cell_bounds[i + 1]].copy()


class BatchedAPI:
    """Batched APIs: the same information for every robot of every env at once."""

    def __init__(self, snapshot: Snapshot) -> None:
        self._s = snapshot

    def get_neighbor_id_list(self) -> tuple[np.ndarray, np.ndarray]:
        """Neighbour ids ``[E, N, K]`` (int, nearest first, K = n_hn = 6, padded with -1) and the mask
        ``[E, N, K]`` (bool, True for a real neighbour within r_sense)."""
        return self._s.neighbor_ids.copy(), self._s.neighbor_mask.copy()

    def get_robot_position_and_velocity(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions (m) and velocities (m/s) of all robots, each ``[E, N, 2]``."""
        return self._s.position.copy(), self._s.velocity.copy()

    def get_neighbor_position_and_velocity(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Absolute positions and velocities of each robot's neighbours ``[E, N, K, 2]`` (zero where
        padded) and the neighbour mask ``[E, N, K]``."""
        s = self._s
        ids = np.where(s.neighbor_mask, s.neighbor_ids, 0)
        env = np.arange(s.n_envs)[:, None, None]
        m = s.neighbor_mask[..., None]
        return s.position[env, ids] * m, s.velocity[env, ids] * m, s.neighbor_mask.copy()

    def get_target_cell_position(self) -> np.ndarray:
        """Target-cell positions ``[E, N, 2]``: the nearest cell while outside the region, the robot's own
        position once inside."""
        return self._s.target_cell.copy()

    def is_within_target_region(self) -> np.ndarray:
        """``[E, N]`` bool, True when the robot is inside the target region."""
        return self._s.in_region.copy()

    def get_unoccupied_cells_position(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions ``[E, N, M, 2]`` of the unoccupied cells each robot senses within r_sense
        (M = n_hc = 80, zero where padded) and the mask ``[E, N, M]`` (True for a real cell)."""
        return self._s.cell_pos.copy(), self._s.cell_mask.copy()


API_CLASSES = {"robot": RobotAPI, "batched": BatchedAPI}
ENTRY_POINTS = {
    "robot": {"robot_policy": ["robot_id"], "compute_reward": ["robot_id"]},
    "batched": {"robot_policy": [], "compute_reward": []},
}


def api_names(mode: Mode) -> list[str]:
    """Public API function names of a mode, in documentation order."""
    cls = API_CLASSES[mode]
    return [n for n, v in vars(cls).items() if not n.startswith("_") and callable(v) and n != "bind"]


def api_namespace(snapshot: Snapshot, mode: Mode, env: int = 0, kind: str = "policy") -> tuple[dict, object]:
    """Names the generated functions may call: bound API functions and the constants. ``kind`` ``"reward"``
    gives ``r_avoid`` the snapshot's ``reward_r_avoid`` where one is set.

    Returns the namespace and the API object (for a robot-mode runner to ``bind`` another env).
    """
    api = RobotAPI(snapshot, env) if mode == "robot" else BatchedAPI(snapshot)
    ns = {name: getattr(api, name) for name in api_names(mode)}
    ns.update(
        r_avoid=snapshot.reward_r_avoid
        if kind == "reward" and snapshot.reward_r_avoid is not None
        else snapshot.r_avoid,
        r_sense=snapshot.r_sense,
        l_cell=float(snapshot.l_cell[env]) if mode == "robot" else snapshot.l_cell.copy(),
        n_robots=snapshot.n_robots,
    )
    return ns, api


def render_api_section(mode: Mode = "robot") -> str:
    """The prompt's basic-API section: Python stubs with the real signatures and docstrings."""
    cls = API_CLASSES[mode]
    lines = ["```python"]
    for name in api_names(mode):
        fn = getattr(cls, name)
        sig = inspect.signature(fn)
        params = [p for p in sig.parameters.values() if p.name != "self"]
        ret = sig.return_annotation
        ret_s = f" -> {ret}" if ret is not inspect.Signature.empty else ""
        args = ", ".join(
            f"{p.name}: {p.annotation}" if p.annotation is not inspect.Parameter.empty else p.name for p in params
        )
        doc = inspect.getdoc(fn) or ""
        lines.append(f"def {name}({args}){ret_s}:")
        lines.append('    """' + doc.replace("\n", "\n    ") + '"""')
        lines.append("")
    for cname, cdoc in CONSTANTS_DOC.items():
        shape = " ([E] array in batched mode)" if (cname == "l_cell" and mode == "batched") else ""
        kind = "int" if cname == "n_robots" else "float"
        lines.append(f"{cname}: {kind}  # {cdoc}{shape}")
    lines.append("```")
    return "\n".join(lines)
