"""Render the README's simulator pictures: a crumpled shirt, the same shirt after one
expert fling, and a canonical shirt after the two fold heuristics (camera images).

    python docs/sim_pictures.py        # writes docs/img/sim_{crumpled,flung,folded}_shirt.png
"""

from __future__ import annotations

from pathlib import Path

import cv2

from funnels.perception.metrics import coverage
from funnels.robots.base import MotionStatus, Pose2D
from funnels.robots.sim.backend import SimBackend
from funnels.skills.fold import plan_fold_half, plan_fold_sleeves
from funnels.skills.policies.expert import ExpertPolicy

OUT = Path(__file__).parent / "img"


def run(backend: SimBackend, action) -> None:
    motion = backend.start(action)
    while motion.poll() is MotionStatus.RUNNING:
        pass
    if motion.status is not MotionStatus.SUCCESS:
        raise SystemExit(f"{type(action).__name__} failed: {motion.reason}")


def save(name: str, backend: SimBackend) -> float:
    obs = backend.observe()
    cv2.imwrite(str(OUT / f"sim_{name}_shirt.png"), cv2.cvtColor(obs.rgb[60:420, 60:420], cv2.COLOR_RGB2BGR))
    return coverage(obs.truth["mask"], obs.truth["goal_mask"])


def main() -> None:
    b = SimBackend(seed=0, kind="hard")
    try:
        b.reset()
        print(f"crumpled: coverage {save('crumpled', b):.2f}")
        run(b, ExpertPolicy().act(b.observe(), Pose2D(0.0, 0.0, 0.0), primitives=("fling",)))
        print(f"flung:    coverage {save('flung', b):.2f}")
    finally:
        b.close()
    b = SimBackend(seed=1, kind="canonical")
    try:
        b.reset()
        for plan in (plan_fold_sleeves, plan_fold_half):
            run(b, plan(b.observe().truth["keypoints"], 0.12))
        save("folded", b)
        print("folded:   written")
    finally:
        b.close()


if __name__ == "__main__":
    main()
