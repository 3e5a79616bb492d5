"""``slide_garment``: move a laid-out garment across the table without turning it over.

A two-arm drag from the image alone: both grippers take the cloth on a line across the
slide, ``lead`` ahead of the centre of its mask and ``spread`` either side of it, lift it
and carry it by ``offset``. Pulled from ahead, the cloth behind follows in tension.
Measured on a canonical shirt slid 30 cm (240 vertices): grasped on the centre line at a
6 cm lift, its trailing half folded over and the garment moved 18 cm (R_CA 0.19 after);
10 cm ahead at a 15 cm lift, 29 cm (R_CA 0.03). The funnel's own drag takes the top
corners, and a body slid sideways so lags behind them (a funnelled shirt's centre 17 cm).

What it is for: a garment already funnelled keeps its shape and which side is up, which a
second funnel does not promise (the funnel's reward takes a turned-over garment as
canonical), so ``iron_shirt.yaml`` slides the shirt to lay its other half on the board.
"""

from __future__ import annotations

import numpy as np
from py_trees.common import Status
from pydantic import BaseModel, ConfigDict, Field

from funnels.behaviours.behaviour import SkillError
from funnels.behaviours.registry import Input, register
from funnels.robots.base import DualPickPlace, Observation
from funnels.skills.fold import dual, grasp_on_cloth
from funnels.skills.measure import observed_mask
from funnels.skills.motion import ActionSkill


class SlideParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    offset: tuple[float, float] = Input(description="how far the garment moves on the table: (x, y) in m")
    spread: float = Field(0.13, gt=0, le=0.4, description="grasps this far either side of the cloth's centre, "
                          "across the slide (m)")
    lead: float = Field(0.10, ge=0, le=0.3, description="grasps this far ahead of the cloth's centre, along "
                        "the slide (m), so the cloth behind is pulled rather than pushed")
    lift: float = Field(0.15, gt=0, le=0.3, description="lift while sliding (m)")
    inset: float = Field(0.02, ge=0, le=0.05, description="grasps at least this far inside the cloth's outline (m)")


def plan_slide(obs: Observation, offset: np.ndarray, *, spread: float, lead: float, lift: float, inset: float,
               who: str) -> DualPickPlace:
    """The two-arm slide of the garment in ``obs`` by ``offset`` (see the module docstring)."""
    length = float(np.linalg.norm(offset))
    if length < 1e-3:
        raise SkillError(f"{who}: offset {np.round(offset, 4).tolist()} is no slide (under 1 mm)")
    mask = observed_mask(obs)
    rows, cols = np.nonzero(mask)
    if len(rows) == 0:
        raise SkillError(f"{who}: no cloth in view")
    centre = obs.camera.pixel_to_table(np.array([[cols.mean(), rows.mean()]]))[0]
    across = np.array([-offset[1], offset[0]]) / length
    ahead = offset / length
    picks = [np.r_[centre[:2] + lead * ahead + sign * spread * across, 0.0] for sign in (1, -1)]
    places = [np.r_[p[:2] + offset, 0.0] for p in picks]
    # Each grasp onto the cloth seen (a garment narrower than 2 x spread is taken at its
    # edge); the place keeps the grasp's own offset.
    action = grasp_on_cloth(dual((picks[0], places[0]), (picks[1], places[1]), lift), obs, inset=inset,
                            max_shift=spread, who=who)
    moved = [np.asarray(pick) for pick, _ in (action.left, action.right)]
    return dual(*((m, np.r_[m[:2] + offset, 0.0]) for m in moved), lift)


MAX_MOVES = 4  # a slide the arms can only make in parts: 1/2, 1/4, ... of what is left


def candidates(p: SlideParams) -> list[tuple[float, float, float]]:
    """(part of the offset, lead, lift) in order of preference: the whole slide with the
    grasps as measured best, then nearer the centre and lower (an arm at the edge of its
    reach, a path through an IK branch change), then half the slide (the rest follows)."""
    grasps = [(p.lead, p.lift), (p.lead / 2, p.lift), (p.lead, min(p.lift, 0.10)), (0.0, min(p.lift, 0.10))]
    unique = list(dict.fromkeys(grasps))
    return [(part, lead, lift) for part in (1.0, 0.5) for lead, lift in unique]


@register("slide_garment", params=SlideParams)
class SlideGarment(ActionSkill):
    """Slide the garment across the table by an offset, keeping its shape and which side is up."""

    def on_initialise(self) -> None:
        offset = np.asarray(self.read("offset"), dtype=np.float64)
        if offset.shape != (2,) or not np.all(np.isfinite(offset)):
            raise SkillError(f"{self.name}: offset must be two finite numbers (x, y in m), found {offset.tolist()}")
        self.remaining = offset
        self.moves = 0
        super().on_initialise()

    def plan(self) -> DualPickPlace:
        """The first candidate the backend's dry run passes (without one, the first: the
        backend then says why it cannot)."""
        p: SlideParams = self.params  # type: ignore[assignment]
        obs = self.backend.observe()
        feasible = getattr(self.backend, "check", None)
        first = None
        for part, lead, lift in candidates(p):
            action = plan_slide(obs, self.remaining * part, spread=p.spread, lead=lead, lift=lift, inset=p.inset,
                                who=self.name)
            first = first or (action, part)
            if feasible is None or feasible(action) is None:
                self.part = part
                return action
        action, self.part = first
        return action

    def on_done(self) -> None:
        self.remaining = self.remaining * (1.0 - self.part)
        self.moves += 1

    def on_update(self) -> Status:
        status = super().on_update()
        if status is not Status.SUCCESS or np.linalg.norm(self.remaining) < 1e-3:
            return status
        if self.moves >= MAX_MOVES:
            raise SkillError(f"{self.name}: {np.linalg.norm(self.remaining) * 100:.0f} cm of the slide left after "
                             f"{self.moves} moves (the arms could make only part of each)")
        self.action = self.plan()  # the rest of a slide made in parts
        self.motion = self.backend.start(self.action)
        self.feedback_message = f"{type(self.action).__name__} running (move {self.moves + 1})"
        return Status.RUNNING
