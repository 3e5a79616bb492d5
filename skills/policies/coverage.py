"""A privileged coverage-only fling policy for the simulator: FlingBot's aim without its network.

FlingBot (the paper's "unfolding only" baseline) learns flings that maximise the cloth's
coverage and knows nothing of a goal pose. This policy does that with the true vertices:
of the visible vertices at least ``min_grasp_separation`` apart on the table, it grasps
the pair farthest apart in the flat garment (stretching those two spreads the most
cloth), flings them as wide as ``max_width`` allows, and lays the cloth down at the
table centre along one fixed direction, whatever the target. Which way the garment then
points follows from the grasps alone, as with FlingBot. It only flings; the fold table's
``coverage`` row measures folds after it (paper: 19.6 % for FlingBot).
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import numpy as np

from funnels.perception.goal import canonical_from_goal
from funnels.robots.base import Action, Fling, Observation, Pose2D, require_truth
from funnels.skills.policies.expert import ExpertPolicy


class CoverageFlingPolicy(ExpertPolicy):
    """Coverage-only flings (see the module docstring).

    Args:
        max_width: the widest grasp spacing at the top of a fling (m).
        candidates: visible vertices sampled for grasp pairs (evenly, by index).
        tries: pairs offered to the backend's dry run, farthest apart first, no two
            sharing a grasp vertex.
        place: where the grasp line's midpoint is released (table frame, m).
        direction: the unit (x, y) the cloth is swung towards and laid down along.
        **expert: the expert's visibility, fling height and grasp separation settings.
    """

    name = "coverage_fling"

    def __init__(self, *, max_width: float = 0.6, candidates: int = 150, tries: int = 20,
                 place: tuple[float, float] = (0.0, 0.15), direction: tuple[float, float] = (0.0, -1.0),
                 **expert: Any) -> None:
        super().__init__(**expert)
        self.max_width = max_width
        self.candidates = candidates
        self.tries = tries
        self.place = place
        self.direction = direction

    def act(self, obs: Observation, target: Pose2D, *, primitives: Sequence[str] = ("fling",),
            refused: Sequence[Action] = (), feasible: Callable[[Action], str | None] | None = None) -> Action:
        if "fling" not in primitives:
            raise ValueError("the coverage-fling policy only flings (primitives: fling or both)")
        verts = np.asarray(require_truth(obs, "vertices", "the coverage-fling policy"), dtype=np.float64)
        goal_now = require_truth(obs, "goal_vertices", "the coverage-fling policy")
        flat = canonical_from_goal(goal_now, Pose2D(*require_truth(obs, "goal_pose", "the coverage-fling policy")))
        pairs = self.grasp_pairs(verts, flat, np.flatnonzero(self.visible(obs, verts)))
        if not pairs:
            raise ValueError(f"no two visible vertices lie {self.min_grasp_separation * 100:.0f} cm apart")
        seen = {(a.left, a.right) for a in refused if isinstance(a, Fling)}
        flings = [f for f in (self.fling(verts, flat, i, j) for i, j in pairs) if (f.left, f.right) not in seen]
        self.last_info = {"primitive": "fling"}
        if feasible is not None:
            for fling in flings:
                if feasible(fling) is None:
                    return fling
        return flings[0] if flings else self.fling(verts, flat, *pairs[0])  # the backend says why not

    def grasp_pairs(self, verts: np.ndarray, flat: np.ndarray, visible: np.ndarray) -> list[tuple[int, int]]:
        """Visible pairs at least ``min_grasp_separation`` apart on the table, farthest
        apart in the flat garment first."""
        if len(visible) == 0:
            raise ValueError("no cloth vertex is visible to the camera")
        ids = visible[np.linspace(0, len(visible) - 1, min(self.candidates, len(visible))).astype(int)]
        spread = np.linalg.norm(flat[ids, None, :2] - flat[None, ids, :2], axis=2)
        apart = np.linalg.norm(verts[ids, None, :2] - verts[None, ids, :2], axis=2)
        spread[(apart < self.min_grasp_separation) | np.tri(len(ids), dtype=bool)] = -1.0
        pairs, used = [], set()
        for flat_index in np.argsort(spread, axis=None)[::-1]:
            a, b = np.unravel_index(flat_index, spread.shape)
            if spread[a, b] < 0 or len(pairs) == self.tries:
                break
            # Each pair elsewhere: a grasp out of reach has its neighbours out of reach too.
            if a in used or b in used:
                continue
            used.update((a, b))
            pairs.append((int(ids[a]), int(ids[b])))
        return pairs

    def fling(self, verts: np.ndarray, flat: np.ndarray, i: int, j: int) -> Fling:
        if verts[i, 0] > verts[j, 0]:  # the left arm stands at -x: it takes the grasp on its side
            i, j = j, i
        width = min(float(np.linalg.norm(flat[i, :2] - flat[j, :2])), self.max_width)
        return Fling(left=tuple(float(c) for c in verts[i]), right=tuple(float(c) for c in verts[j]),
                     height=self.fling_height, direction=self.direction, place=self.place, width=width)
