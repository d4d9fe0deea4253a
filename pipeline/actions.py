"""The robot's action set, shared by the simulation, the human study and replay.

Cells are ``(x, y)`` integer pairs on an N×N grid. An action is an index into
:data:`ACTIONS`; its move is ``DELTAS[a] = (dx, dy)``. "N" means +y, "E" means +x.
The order is fixed because saved classifiers and exported labels use the index.
"""

from __future__ import annotations

import numpy as np

#: Action names, in index order.
ACTIONS: tuple[str, ...] = ("stay", "N", "NE", "E", "SE", "S", "SW", "W", "NW")

#: ``(dx, dy)`` for each action, shape ``(9, 2)``.
DELTAS: np.ndarray = np.array(
    [(0, 0), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1)],
    dtype=np.int64,
)
DELTAS.setflags(write=False)

N_ACTIONS = len(ACTIONS)


def action_between(cell: tuple[int, int], next_cell: tuple[int, int]) -> int:
    """The action index that moves ``cell`` to the neighbouring ``next_cell``.

    Raises ValueError if the two cells are not neighbours (or equal).
    """
    d = (next_cell[0] - cell[0], next_cell[1] - cell[1])
    for a, (dx, dy) in enumerate(DELTAS.tolist()):
        if (dx, dy) == d:
            return a
    raise ValueError(f"cells {tuple(cell)} and {tuple(next_cell)} are not neighbours")
