"""Kinematics of the two UR5 arms (pinocchio): IK, reach, joint limits, arm-arm clearance.

Both backends check every planned end-effector path here *before* anything moves, so a
sim action and a real action are refused for the same reasons.

Layout (table frame, metres): the ``left`` arm's base sits at ``(-base_x, 0, 0)`` facing
+x, the ``right`` arm's at ``(+base_x, 0, 0)`` facing -x, both at table height, so they
face each other across the table. The end effector ("EE") is the gripper tip, a fixed
``tool_length`` along the UR5 ``tool0`` z axis.

IK is damped least squares on a position task (hard) plus a "tool points down" task
(weighted, soft): near the table a grasp or place must be close to top-down
(``max_tilt_low``); high up (a fling) the wrist may tilt so the arms reach 0.7 m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

ARMS: tuple[str, str] = ("left", "right")
JOINT_NAMES: tuple[str, ...] = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)


def ur5_urdf_path() -> tuple[Path, Path]:
    """The example-robot-data UR5 URDF and the package dir its ``package://`` URIs need."""
    import pinocchio

    # pinocchio lives in <site>/cmeel.prefix/lib/pythonX.Y/site-packages/pinocchio
    prefix = Path(pinocchio.__file__).resolve().parents[4]
    share = prefix / "share"
    urdf = share / "example-robot-data" / "robots" / "ur_description" / "urdf" / "ur5_robot.urdf"
    if not urdf.exists():
        raise FileNotFoundError(
            f"UR5 model not found at {urdf}; install it with `pip install example-robot-data`"
        )
    return urdf, share


@lru_cache(maxsize=1)
def _ur5_model():
    import pinocchio as pin

    urdf, _ = ur5_urdf_path()
    return pin.buildModelFromUrdf(str(urdf))


@dataclass
class KinematicsConfig:
    """Where the arms stand and what counts as feasible.

    Attributes:
        base_x: distance of each base from the table centre along x.
        tool_length: gripper tip offset along tool0's z axis.
        home: (x, y, z) EE home position of the *left* arm (the right one is mirrored).
        link_radius: capsule radius used for arm-arm clearance.
        min_clearance: the smallest allowed surface distance between the two arms.
        workspace_min / workspace_max: EE bounds in the table frame.
        max_tilt_low: largest allowed angle between the tool axis and straight down
            below ``low_height`` (grasps, places, ironing).
        low_height: see ``max_tilt_low``.
        position_tol: IK position error above which a point counts as unreachable.
        max_joint_speed: rad/s; a planned path faster than this is refused (see below).
        min_elbow: rad; a straighter elbow counts as out of reach (near the singularity
            the IK would track a point only by flipping branch a moment later).
        base_z: height of the arms' pedestals above the table top.
    """

    base_x: float = 0.62
    tool_length: float = 0.12
    home: tuple[float, float, float] = (-0.35, 0.0, 0.45)
    link_radius: float = 0.05
    min_clearance: float = 0.02
    workspace_min: tuple[float, float, float] = (-0.9, -0.8, -0.02)
    workspace_max: tuple[float, float, float] = (0.9, 0.8, 1.1)
    max_tilt_low: float = math.radians(35.0)
    low_height: float = 0.2
    position_tol: float = 0.004
    # Catches IK branch flips (jumps of ~pi between samples). The UR5's own limit is
    # 3.15 rad/s; a fling's fastest moves reach 3.4-6.6 rad/s at the wrist in these
    # samples, so the real backend must time-scale those (not done here).
    max_joint_speed: float = 10.0
    min_elbow: float = 0.2
    base_z: float = 0.25  # on pedestals: from table height a 0.7 m fling lift is at the reach limit

    def base_pose(self, arm: str) -> np.ndarray:
        """4x4 base -> table transform of ``arm``."""
        t = np.eye(4)
        if arm == "left":
            t[:3, 3] = (-self.base_x, 0.0, self.base_z)
        elif arm == "right":
            t[:3, :3] = np.diag([-1.0, -1.0, 1.0])  # yaw pi: faces -x
            t[:3, 3] = (self.base_x, 0.0, self.base_z)
        else:
            raise ValueError(f"arm must be 'left' or 'right', not {arm!r}")
        return t

    def home_position(self, arm: str) -> np.ndarray:
        h = np.array(self.home, dtype=np.float64)
        if arm == "right":
            h[0] = -h[0]
        return h


@dataclass
class IKResult:
    q: np.ndarray
    position_error: float
    tilt: float  # radians between tool axis and straight down
    iterations: int

    @property
    def ok(self) -> bool:
        return math.isfinite(self.position_error)


@dataclass
class PathCheck:
    """Joint path of one arm over a sampled EE path, or the reason it is infeasible."""

    q: np.ndarray  # (T, 6)
    ok: bool
    reason: str = ""


class UR5Arm:
    """One UR5 at a fixed base: forward kinematics, IK and link points in the table frame."""

    def __init__(self, arm: str, config: KinematicsConfig | None = None) -> None:
        import pinocchio as pin

        self._pin = pin
        self.arm = arm
        self.config = config or KinematicsConfig()
        self.model = _ur5_model()
        self.data = self.model.createData()
        self.tool_frame = self.model.getFrameId("tool0")
        self.base = self.config.base_pose(arm)
        self.base_inv = np.linalg.inv(self.base)
        self.lower = self.model.lowerPositionLimit.copy()
        self.upper = self.model.upperPositionLimit.copy()
        # Keep the elbow above the shoulder (the branch a top-down table robot uses).
        self.lower[1], self.upper[1] = -math.pi, 0.0
        # ... and the elbow bent one way: crossing 0 is the elbow singularity, where IK
        # would flip branch instead of reporting the point out of reach.
        self.lower[2] = 0.05
        self.home_q = self._solve_home()

    # --------------------------------------------------------------------- kinematics
    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """EE position (3,) and tool rotation (3, 3) in the table frame."""
        pin = self._pin
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateFramePlacement(self.model, self.data, self.tool_frame)
        m = self.data.oMf[self.tool_frame]
        rot = self.base[:3, :3] @ m.rotation
        pos = self.base[:3, :3] @ m.translation + self.base[:3, 3] + rot[:, 2] * self.config.tool_length
        return pos, rot

    def link_points(self, q: np.ndarray) -> np.ndarray:
        """Joint origins, tool0 and the EE in the table frame (8, 3): the arm's skeleton."""
        pin = self._pin
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateFramePlacement(self.model, self.data, self.tool_frame)
        pts = [self.data.oMi[i].translation for i in range(1, self.model.njoints)]
        m = self.data.oMf[self.tool_frame]
        pts.append(m.translation)
        pts.append(m.translation + m.rotation[:, 2] * self.config.tool_length)
        pts = np.asarray(pts)
        return pts @ self.base[:3, :3].T + self.base[:3, 3]

    def ik(
        self,
        target: np.ndarray,
        q0: np.ndarray | None = None,
        *,
        down_weight: float = 0.5,
        max_iter: int = 60,
        damping: float = 1e-3,
    ) -> IKResult:
        """Damped least-squares IK for the EE position, tool softly pointing down.

        Returns the best configuration found; ``position_error`` tells how close it got.
        """
        q = (self.home_q if q0 is None else q0).copy()
        q, it = self._dls(target, q, down_weight, max_iter, damping)
        pos, _ = self.fk(q)
        if np.linalg.norm(pos - np.asarray(target, float)) > 1e-4 and down_weight > 0:
            # The soft "down" task can hold the arm back near the edge of its reach: finish
            # on position alone; the caller decides whether the tilt is acceptable.
            q, it2 = self._dls(target, q, 0.0, max_iter, damping)
            it += it2
        pos, rot = self.fk(q)
        err_p = float(np.linalg.norm(pos - np.asarray(target, float)))
        tilt = float(math.acos(np.clip(-rot[2, 2], -1.0, 1.0)))
        return IKResult(q=q, position_error=err_p, tilt=tilt, iterations=it)

    def _dls(
        self, target: np.ndarray, q: np.ndarray, down_weight: float, max_iter: int, damping: float
    ) -> tuple[np.ndarray, int]:
        pin = self._pin
        target_b = self.base_inv[:3, :3] @ np.asarray(target, float) + self.base_inv[:3, 3]
        down_b = self.base_inv[:3, :3] @ np.array([0.0, 0.0, -1.0])
        L = self.config.tool_length
        it = 0
        for it in range(1, max_iter + 1):
            pin.forwardKinematics(self.model, self.data, q)
            pin.updateFramePlacement(self.model, self.data, self.tool_frame)
            m = self.data.oMf[self.tool_frame]
            z = m.rotation[:, 2]
            p = m.translation + z * L
            e_p = target_b - p
            e_o = np.cross(z, down_b)
            err_p = float(np.linalg.norm(e_p))
            if err_p < 1e-4 and (down_weight == 0 or np.linalg.norm(e_o) < 1e-3):
                break
            J = pin.computeFrameJacobian(self.model, self.data, q, self.tool_frame, pin.LOCAL_WORLD_ALIGNED)
            r = z * L
            skew = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
            Jp = J[:3] - skew @ J[3:]
            # Position first; "tool down" only in the position task's null space.
            Jp_pinv = Jp.T @ np.linalg.inv(Jp @ Jp.T + damping * np.eye(3))
            dq = Jp_pinv @ e_p
            Jo = J[3:]
            null = np.eye(6) - Jp_pinv @ Jp
            Jon = Jo @ null
            dq += null @ (Jon.T @ np.linalg.solve(Jon @ Jon.T + damping * np.eye(3), down_weight * e_o))
            step = np.linalg.norm(dq)
            if step > 0.5:  # keep DLS steps small so it tracks one IK branch
                dq *= 0.5 / step
            q = np.clip(q + dq, self.lower, self.upper)
        return q, it

    def _solve_home(self) -> np.ndarray:
        # Seed: elbow up, wrist down, pointing at the table centre.
        seed = np.array([0.0, -1.9, 1.9, -1.57, -1.57, 0.0])
        res = self.ik(self.config.home_position(self.arm), seed, max_iter=200)
        return res.q

    # ------------------------------------------------------------------- feasibility
    def check_point(self, target: np.ndarray, q0: np.ndarray | None = None) -> tuple[IKResult, str]:
        """IK plus the feasibility rules for one EE point; reason is "" when feasible."""
        cfg = self.config
        target = np.asarray(target, float)
        lo, hi = np.array(cfg.workspace_min), np.array(cfg.workspace_max)
        if target[2] < lo[2]:  # the commonest bad target, and the one worth naming
            return IKResult(q0 if q0 is not None else self.home_q, math.inf, 0.0, 0), (
                f"{self.arm} arm: target {np.round(target, 3).tolist()} is below the table (the floor of the "
                f"workspace is z = {lo[2]:g} m)"
            )
        if np.any(target < lo) or np.any(target > hi):
            return IKResult(q0 if q0 is not None else self.home_q, math.inf, 0.0, 0), (
                f"{self.arm} arm: target {np.round(target, 3).tolist()} is outside the workspace "
                f"{list(cfg.workspace_min)}..{list(cfg.workspace_max)}"
            )
        # One constant weight: a weight that varied with height made the wrist swing
        # fast during a fling's lay-down (measured 7 rad/s).
        w = 0.5
        res = self.ik(target, q0, down_weight=w)
        if res.position_error > cfg.position_tol and q0 is not None:
            res2 = self.ik(target, None, down_weight=w, max_iter=120)  # retry from home before giving up
            if res2.position_error < res.position_error:
                res = res2
        if res.position_error > cfg.position_tol:
            dist = float(np.linalg.norm(target[:2] - self.base[:2, 3]))
            return res, (
                f"{self.arm} arm cannot reach {np.round(target, 3).tolist()} "
                f"({dist:.2f} m from its base; IK error {res.position_error * 100:.1f} cm)"
            )
        if res.q[2] < cfg.min_elbow:
            dist = float(np.linalg.norm(target[:2] - self.base[:2, 3]))
            return res, (
                f"{self.arm} arm cannot reach {np.round(target, 3).tolist()} "
                f"({dist:.2f} m from its base; only with the elbow straight)"
            )
        if target[2] < cfg.low_height and res.tilt > cfg.max_tilt_low:
            return res, (
                f"{self.arm} arm reaches {np.round(target, 3).tolist()} only tilted "
                f"{math.degrees(res.tilt):.0f} deg from top-down (max {math.degrees(cfg.max_tilt_low):.0f})"
            )
        pts = self.link_points(res.q)
        if pts[1:-1, 2].min() < -0.01:  # a joint (not the tip) below the table top
            return res, f"{self.arm} arm would hit the table reaching {np.round(target, 3).tolist()}"
        return res, ""

    def solve_path(self, times: np.ndarray, points: np.ndarray, q_start: np.ndarray | None = None) -> PathCheck:
        """IK along a sampled EE path (T, 3), warm-started point to point."""
        q_prev = self.home_q if q_start is None else q_start
        qs = np.zeros((len(points), 6))
        for k, (t, pt) in enumerate(zip(times, points)):
            res, reason = self.check_point(pt, q_prev)
            if reason:
                return PathCheck(qs[:k], False, f"{reason} at t={t:.2f} s")
            if k > 0:
                dt = max(times[k] - times[k - 1], 1e-6)
                speed = float(np.abs(res.q - q_prev).max() / dt)
                if speed > self.config.max_joint_speed:
                    return PathCheck(qs[:k], False, (
                        f"{self.arm} arm: joint speed {speed:.1f} rad/s at t={t:.2f} s exceeds "
                        f"{self.config.max_joint_speed} (the path needs an IK branch change)"
                    ))
            qs[k] = res.q
            q_prev = res.q
        return PathCheck(qs, True)


def segment_distance(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> float:
    """Smallest distance between segments p0-p1 and q0-q1 (clamped closest points)."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a, e, f = d1 @ d1, d2 @ d2, d2 @ r
    if a < 1e-12 and e < 1e-12:
        return float(np.linalg.norm(r))
    if a < 1e-12:
        s, t = 0.0, np.clip(f / e, 0, 1)
    else:
        c = d1 @ r
        if e < 1e-12:
            s, t = np.clip(-c / a, 0, 1), 0.0
        else:
            b = d1 @ d2
            den = a * e - b * b
            s = np.clip((b * f - c * e) / den, 0, 1) if den > 1e-12 else 0.0
            t = (b * s + f) / e
            if t < 0:
                t, s = 0.0, np.clip(-c / a, 0, 1)
            elif t > 1:
                t, s = 1.0, np.clip((b - c) / a, 0, 1)
    return float(np.linalg.norm(p0 + d1 * s - (q0 + d2 * t)))


def arm_clearance(points_a: np.ndarray, points_b: np.ndarray, radius: float) -> float:
    """Surface distance between two arms modelled as capsule chains through their skeletons."""
    best = math.inf
    for i in range(1, len(points_a) - 1):  # skip the base segment (it never moves)
        for j in range(1, len(points_b) - 1):
            d = segment_distance(points_a[i], points_a[i + 1], points_b[j], points_b[j + 1])
            best = min(best, d)
    return best - 2 * radius


@dataclass
class DualArm:
    """Both arms, and the joint-space check of a two-arm EE plan."""

    config: KinematicsConfig = field(default_factory=KinematicsConfig)

    def __post_init__(self) -> None:
        self.arms = {a: UR5Arm(a, self.config) for a in ARMS}

    def home_q(self) -> dict[str, np.ndarray]:
        return {a: arm.home_q.copy() for a, arm in self.arms.items()}

    def home_positions(self) -> dict[str, np.ndarray]:
        return {a: self.arms[a].fk(self.arms[a].home_q)[0] for a in ARMS}

    def reachable(self, arm: str, point: np.ndarray) -> tuple[bool, str]:
        """Whether ``arm`` can reach ``point`` top-down (no path, no clearance check)."""
        _, reason = self.arms[arm].check_point(np.asarray(point, float))
        return not reason, reason

    def solve(
        self,
        times: np.ndarray,
        paths: dict[str, np.ndarray],
        q_start: dict[str, np.ndarray] | None = None,
    ) -> tuple[dict[str, np.ndarray], str]:
        """Joint trajectories (T, 6) per arm for EE paths sampled at ``times``.

        Returns ``(q, reason)``; ``reason`` is "" when both paths are feasible and the arms
        keep ``min_clearance`` apart at every sample.
        """
        q: dict[str, np.ndarray] = {}
        for arm in ARMS:
            start = None if q_start is None else q_start.get(arm)
            chk = self.arms[arm].solve_path(times, paths[arm], start)
            if not chk.ok:
                return q, chk.reason
            q[arm] = chk.q
        r = self.config.link_radius
        for k in range(len(times)):
            pa = self.arms["left"].link_points(q["left"][k])
            pb = self.arms["right"].link_points(q["right"][k])
            c = arm_clearance(pa, pb, r)
            if c < self.config.min_clearance:
                return q, (
                    f"the arms would come {max(c, 0.0) * 100:.1f} cm apart at t={times[k]:.2f} s "
                    f"(min {self.config.min_clearance * 100:.0f} cm)"
                )
        return q, ""
