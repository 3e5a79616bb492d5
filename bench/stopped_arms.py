"""Actions refused from where a stopped motion left the arms, and how many going home first saves.

Run: ``python bench/stopped_arms.py`` (``--flings N``, default 36; ``--picks N`` per stop,
default 3; ``--seed``). Kinematics only (pinocchio IK and the arms' capsule clearance, as
``SimBackend.start`` checks them), no cloth: a few seconds.

A motion that fails part-way (a cloth blow-up, a cancel) leaves both arms where it
stopped. Random flings on the table, each stopped at a random time after the first fifth of
its path, are followed by a random pick&place near the table centre by the arm on its
side: the table counts those feasible from home but refused from the stopped arms, by
reason, and those that the plan via home (``plan_action(via_home=True)``) lets through.
"""

from __future__ import annotations

import argparse
import collections

import numpy as np

from funnels.robots.base import Fling, PickPlace
from funnels.robots.kinematics import DualArm
from funnels.robots.plans import PlanConfig, plan_action


def refusal(kin: DualArm, cfg: PlanConfig, action, q_start: dict, *, arm: str | None = None,
            via_home: bool = False) -> tuple[str, dict]:
    """(why ``action`` is refused from joints ``q_start``, "" if it is not; its joint path)."""
    home = kin.home_positions()
    start = {a: kin.arms[a].fk(q)[0] for a, q in q_start.items()}
    times, paths = plan_action(action, start, home, cfg, arm=arm, via_home=via_home).sample(0.05)
    q, reason = kin.solve(times, paths, q_start)
    return reason, q


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flings", type=int, default=36)
    ap.add_argument("--picks", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    kin, cfg, rng = DualArm(), PlanConfig(), np.random.default_rng(args.seed)
    kinds: collections.Counter[str] = collections.Counter()
    tried = blocked = rescued = flings = 0
    while flings < args.flings:
        centre, half, angle = rng.uniform(-0.25, 0.25, 2), rng.uniform(0.03, 0.2), rng.uniform(-0.6, 0.6)
        n = np.array([np.cos(angle), np.sin(angle)])
        fling = Fling(left=(*(centre - n * half), 0.01), right=(*(centre + n * half), 0.01), height=0.6,
                      direction=(-n[1], n[0]), width=0.4)
        reason, q = refusal(kin, cfg, fling, kin.home_q())
        if reason:
            continue  # not a fling the backend would start
        flings += 1
        k = int(rng.integers(len(q["left"]) // 5, len(q["left"])))
        stopped = {a: q[a][k] for a in q}
        for _ in range(args.picks):
            pick = rng.uniform(-0.3, 0.3, 2)
            place = pick + rng.uniform(-0.15, 0.15, 2)
            pp = PickPlace(pick=(*pick, 0.0), place=(*place, 0.0), lift=0.1)
            arm = "left" if pick[0] < 0 else "right"
            if refusal(kin, cfg, pp, kin.home_q(), arm=arm)[0]:
                continue  # refused from home too: not the stopped arms' doing
            tried += 1
            reason = refusal(kin, cfg, pp, stopped, arm=arm)[0]
            if reason:
                blocked += 1
                kinds["clearance" if "apart" in reason else reason.split(":")[0][:40]] += 1
                rescued += not refusal(kin, cfg, pp, stopped, arm=arm, via_home=True)[0]
    print(f"{'from the stopped arms':<32}{'pick&places':>12}")
    print(f"{'feasible from home':<32}{tried:>12}")
    print(f"{'refused':<32}{blocked:>12}")
    for kind, count in kinds.most_common():
        print(f"{'  ' + kind:<32}{count:>12}")
    print(f"{'planned via home instead':<32}{rescued:>12}")
    print(f"summary: {flings} stopped flings: {blocked} of {tried} pick&places feasible from home refused from "
          f"where they stopped, {rescued} of those {blocked} pass via home")


if __name__ == "__main__":
    main()
