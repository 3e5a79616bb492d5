"""``iron_side``: the open-loop ironing stroke of Cloth Funnels.

The garment is first canonicalize-aligned to a pose that lays one side on the board (the
tree does that with ``canonicalize_align``); this skill then runs one stroke along the
board and back with the iron-holding arm, with no perception. On the sim it also measures
the result: the fraction of each of the garment's halves that lay flat on the board.

Which half that is, is the cloth's own (its left: canonical x < 0), not the one the
funnel meant: the funnel's reward counts a mirrored garment (turned over) as canonical,
and a turned-over shirt laid for its left side puts its right half on the board. So each
stroke measures both halves and the result keeps the best of all strokes per half: after
``iron_shirt.yaml`` it says whether both halves were ironed, or one twice.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from funnels.behaviours.behaviour import SkillError
from funnels.behaviours.registry import Output, register
from funnels.robots.base import IronStroke, Observation
from funnels.skills.motion import ActionSkill

HALVES = ("left", "right")


class Board(BaseModel):
    """The ironing board in the table frame."""

    model_config = ConfigDict(extra="forbid")
    center: tuple[float, float]
    size: tuple[float, float] = Field(description="(along x, along y) in m; the stroke runs along the longer")
    height: float = Field(0.0, description="its top above the table (m)")


class IronParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    side: Literal["left", "right"] = Field(description="the side the funnel laid on the board (for the log)")
    board: Board | None = Field(None, description="where the board is (none: the backend's own, as the sim's "
                                                  "ironing scene has)")
    margin: float = Field(0.08, ge=0, description="stroke ends this far inside the board's ends (m)")
    result: str = Output("{ironed}", description="{left, right: the most of that half of the garment flat on "
                                                 "the board in any stroke so far} (sim)")


def flat_on_board(obs: Observation, board: Board, tolerance: float = 0.03) -> dict[str, float] | None:
    """Per half of the garment (its own: canonical x < 0 is ``left``, measured on the goal
    shape so it does not depend on where the cloth went), the fraction of its vertices
    lying flat on the board: over it and within ``tolerance`` of its top (a flat two-layer
    shirt in the sim lies 1-4 cm up, seams and all; a crumpled one piles higher). None
    without sim truth."""
    truth = obs.truth or {}
    if "vertices" not in truth or "goal_vertices" not in truth:
        return None
    from funnels.perception.goal import canonical_from_goal
    from funnels.robots.base import Pose2D

    canonical = canonical_from_goal(truth["goal_vertices"], Pose2D(*truth["goal_pose"]))
    v = np.asarray(truth["vertices"])
    (cx, cy), (sx, sy) = board.center, board.size
    on = (np.abs(v[:, 0] - cx) <= sx / 2) & (np.abs(v[:, 1] - cy) <= sy / 2) & \
        (np.abs(v[:, 2] - board.height) <= tolerance)
    halves = {"left": canonical[:, 0] < 0, "right": canonical[:, 0] > 0}
    return {h: float(on[m].mean()) if m.any() else 0.0 for h, m in halves.items()}


@register("iron_side", params=IronParams)
class IronSide(ActionSkill):
    """Iron one side of a garment laid on the board: one stroke along the board and back."""

    def which_board(self) -> Board:
        """The tree's board, else the backend's (one source: the sim draws and masks it)."""
        p: IronParams = self.params  # type: ignore[assignment]
        if p.board is not None:
            return p.board
        own = getattr(self.backend, "ironing_board", lambda: None)()
        if own is None:
            raise SkillError(f"backend '{self.backend.name}' has no ironing board of its own: give iron_side a "
                             "'board' (center, size, height in the table frame, m)")
        center, size, height = own
        return Board(center=center, size=size, height=height)

    def plan(self) -> IronStroke:
        p: IronParams = self.params  # type: ignore[assignment]
        self._board = board = self.which_board()
        (cx, cy), (sx, sy) = board.center, board.size
        axis = np.array([1.0, 0.0]) if sx >= sy else np.array([0.0, 1.0])
        half = max(sx, sy) / 2 - p.margin
        self.before = self.backend.observe()
        ends = [np.array([cx, cy]) + sign * half * axis for sign in (-1, 1)]
        return IronStroke(path=tuple((float(e[0]), float(e[1]), board.height) for e in ends))

    def on_done(self) -> None:
        p: IronParams = self.params  # type: ignore[assignment]
        flat = flat_on_board(self.before, self._board)
        path = self.refs["result"]
        best = dict(self._bb.get(path)) if self._bb.exists(path) else {}
        if flat is not None:
            for h in HALVES:
                self.log.scalar(f"metrics/ironed_{h}", flat[h])
                best[h] = max(flat[h], best.get(h) or 0.0)  # every stroke so far
            self.feedback_message = f"laid for its {p.side} side: " + ", ".join(
                f"{h} half {flat[h]:.0%} flat on the board" for h in HALVES)
        else:
            best.update({h: best.get(h) for h in HALVES})
        self.write("result", best)
