"""The paper's reaching task (Section IV-A): an N×N grid with a true goal and a distractor.

Cells are ``(x, y)``; a cell's state index is ``x * grid + y``. An episode starts on
a cell that is neither the true goal nor the distractor (or on a fixed start), lasts
``2 * grid`` steps and does not end at the goal. A move off the grid leaves the
gripper where it is (``off_grid="stay"``, the default) or slides it along the wall
(``"slide"``); the reward depends only on the cell entered (staying included).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from pipeline.actions import DELTAS, N_ACTIONS

Cell = tuple[int, int]

#: What a move off the grid does (:attr:`ReachTask.off_grid`); the first is the default.
OFF_GRID: tuple[str, ...] = ("stay", "slide")

#: The paper's six distractor placements (Section IV-A), as functions of the grid size N.
PLACEMENTS: dict[str, Callable[[int], Cell]] = {
    "0,0": lambda n: (0, 0),
    "0,N-1": lambda n: (0, n - 1),
    "N-1,0": lambda n: (n - 1, 0),
    "N-2,N-1": lambda n: (n - 2, n - 1),
    "N-1,N-2": lambda n: (n - 1, n - 2),
    "N-1,N-1": lambda n: (n - 1, n - 1),
}


def paper_placements(grid: int) -> list[Cell]:
    """The six distractor cells of the paper on a ``grid``×``grid`` task, in the paper's order."""
    return [place(grid) for place in PLACEMENTS.values()]


@dataclass(frozen=True)
class ReachTask:
    """The reaching task; all tables below are derived from these fields."""

    grid: int = 15
    """Side N of the square grid (the paper: 15, so |S| = 225)."""
    goal: Cell | None = None
    """True goal cell; None means (N-1, N-1) as in the paper."""
    distractor: Cell = (0, 0)
    """The cell the simulated teacher believes is the goal."""
    start: Cell | None = None
    """Fixed start cell; None means uniform over cells that are neither goal nor distractor."""
    steps: int | None = None
    """Steps per episode; None means 2·N (the paper's 2·sqrt(|S|))."""
    goal_reward: float = 10.0
    distractor_reward: float = 0.1
    step_reward: float = -0.1
    end_at_goal: bool = False
    """Sensitivity option: end the episode on entering the goal. The paper does not."""
    actions: tuple[int, ...] = tuple(range(N_ACTIONS))
    """Indices into pipeline.actions.ACTIONS the robot may take (default all 9)."""
    off_grid: str = "stay"
    """What a move that would leave the grid does; the paper does not say. "stay"
    (default): the whole move is refused and the gripper stays, the usual gridworld
    convention (and the one a robot controller rejecting an unreachable target
    follows): a move is either made or not. "slide": each coordinate is clipped to the
    grid, so a diagonal move into a wall slides along it (a straight one still stays),
    as a gripper pushed against a physical wall would move."""

    def __post_init__(self) -> None:
        if self.grid < 2:
            raise ValueError(f"grid must be at least 2, got {self.grid}")
        for name in ("goal", "distractor", "start"):
            cell = getattr(self, name)
            if cell is not None:
                object.__setattr__(self, name, (int(cell[0]), int(cell[1])))
                self._check_cell(name, getattr(self, name))
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"steps must be at least 1, got {self.steps}")
        if not self.actions or len(set(self.actions)) != len(self.actions) or not all(
            0 <= a < N_ACTIONS for a in self.actions
        ):
            raise ValueError(f"actions must be distinct indices in 0..{N_ACTIONS - 1}, got {self.actions}")
        object.__setattr__(self, "actions", tuple(int(a) for a in self.actions))
        if self.off_grid not in OFF_GRID:
            raise ValueError(f"off_grid must be one of {OFF_GRID}, got {self.off_grid!r}")
        if self.start is None and self.start_states.size == 0:
            raise ValueError("no cell is left to start from")

    def _check_cell(self, name: str, cell: Cell) -> None:
        if not (0 <= cell[0] < self.grid and 0 <= cell[1] < self.grid):
            raise ValueError(f"{name} {cell} is outside the {self.grid}x{self.grid} grid")

    @property
    def goal_cell(self) -> Cell:
        return self.goal if self.goal is not None else (self.grid - 1, self.grid - 1)

    @property
    def n_states(self) -> int:
        return self.grid * self.grid

    @property
    def n_actions(self) -> int:
        return len(self.actions)

    @property
    def n_steps(self) -> int:
        return self.steps if self.steps is not None else 2 * self.grid

    def state_index(self, cell: Cell) -> int:
        self._check_cell("cell", cell)
        return int(cell[0]) * self.grid + int(cell[1])

    @cached_property
    def cells(self) -> np.ndarray:
        """``(S, 2)`` int64: the (x, y) of each state index."""
        xs, ys = np.divmod(np.arange(self.n_states), self.grid)
        return np.stack([xs, ys], axis=1)

    @cached_property
    def outcome_cells(self) -> np.ndarray:
        """``(S, A, 2)`` int64: the cell each task action leads to (off-grid moves: :attr:`off_grid`)."""
        moved = self.cells[:, None, :] + DELTAS[list(self.actions)][None, :, :]
        if self.off_grid == "slide":
            slid: np.ndarray = np.clip(moved, 0, self.grid - 1)
            return slid
        inside = ((moved >= 0) & (moved < self.grid)).all(axis=2, keepdims=True)
        return np.where(inside, moved, self.cells[:, None, :])

    @cached_property
    def next_state(self) -> np.ndarray:
        """``(S, A)`` int64: the state index each task action leads to."""
        state: np.ndarray = self.outcome_cells[..., 0] * self.grid + self.outcome_cells[..., 1]
        return state

    @cached_property
    def reward(self) -> np.ndarray:
        """``(S,)`` float64: the reward for entering each state."""
        reward = np.full(self.n_states, self.step_reward)
        reward[self.state_index(self.distractor)] = self.distractor_reward
        reward[self.state_index(self.goal_cell)] = self.goal_reward
        return reward

    @cached_property
    def start_states(self) -> np.ndarray:
        """``(n_starts,)`` int64: the states an episode may start in, each equally likely."""
        if self.start is not None:
            return np.array([self.state_index(self.start)])
        excluded = {self.state_index(self.goal_cell), self.state_index(self.distractor)}
        return np.array([s for s in range(self.n_states) if s not in excluded], dtype=np.int64)

    def start_from_uniform(self, u: float) -> int:
        """The start state for one uniform draw ``u`` in [0, 1): index ``floor(u·n_starts)``."""
        starts = self.start_states
        return int(starts[min(int(u * starts.size), starts.size - 1)])
