"""The pybullet world: table, garment soft body, gripper anchors, optional ironing board/iron.

What was measured here (2 cores, pybullet 3.2.7; see SIM_NOTES for the base facts):
    * Table contact dominates the cost: a 478-vertex shirt resting on the table costs
      ~12-15 ms per 1/240 s step with or without self-collision; falling freely 0.6 ms.
      A plane, a box, solver iterations and SDF voxel size made no difference.
    * collisionMargin 0.012 (SIM_NOTES) made the resting two-layer cloth puff up: median
      vertex height 4 cm, 95th percentile 10 cm. 0.008 keeps it flat (front layer at
      2.4 cm, median 0.8 cm) and the layers still held apart in the drops tried; 0.006
      let them pass through each other (SIM_NOTES). We use 0.008.
    * Steps above 1/240 s explode; one ``stepSimulation`` per 1/240 s.
    * Dropped from 1 m, the cloth with springDampingStiffness 0.1 hit the table with
      vertices at 16-27 m/s (a blow-up); 0.2 survived. A crumpled pile never comes to
      rest: its *median* vertex speed stays at 0.05-0.3 m/s (self-collision jitter), so
      "settled" means a mean speed under 0.08 m/s, with a time cap.
    * A 10 cm table top let falling cloth tunnel through; the table is a 1 m slab.

The UR5 arms are kinematic: their joint trajectories come from
:mod:`funnels.robots.kinematics` and drive only the grippers (one tiny body per arm,
no collision shape, teleported each step, with soft-body anchors to the vertices within
2 cm of the grasp point). The arms' links are not in the physics world, so they never
push the cloth; they are reported for logging. The iron is a pose without a collision
shape either, teleported with the iron-holding arm's EE (``load`` says why).
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass, field

import numpy as np

from ..base import SettingError
from .garments import Garment


@dataclass
class Material:
    """pybullet mass-spring cloth parameters (see the module docstring for why)."""

    mass: float = 0.2
    collision_margin: float = 0.008
    elastic_stiffness: float = 20.0
    damping_stiffness: float = 0.2
    bending_stiffness: float = 0.05
    friction: float = 0.8
    # In the ironing scene. 0.8 blew the cloth up under the old pressing iron, and with the
    # iron passing over, iron_shirt.yaml's default run at 0.8 still failed mid-stroke with
    # cloth through the table; at 0.5 it runs (session 17, one task each).
    ironing_friction: float = 0.5
    repulsion_stiffness: float = 0.5
    self_collision: bool = True


@dataclass
class IroningBoard:
    """The ironing surface on the table: centre (x, y), size (x, y), height.

    It runs along y, across the line between the arms' bases: a shirt funnelled upright
    (heading 0, the expert's best pose) 15 cm to either side lays one half on it. A board
    along x would need the shirt a quarter turn round, and a fling to that pose swings
    along the arms' base line, out of their reach.

    Height 0 (the default) is a mat flush with the table: drawn in its own colour, no body
    of its own. A raised board (height > 0, a kinematic box) doubles the cost of every
    physics step with cloth on it (4.7 -> 10.6 s per simulated second, measured) and the
    cloth caught on its edges in spiky tangles the fault monitor did not flag."""

    center: tuple[float, float] = (0.0, 0.0)
    size: tuple[float, float] = (0.3, 0.7)
    height: float = 0.0


@dataclass
class WorldConfig:
    """The world's fixed layout.

    Attributes:
        time_step: physics step (1/240 s; anything larger explodes).
        table_half: table half-extents (x, y) in metres, centred at the origin.
        material: cloth parameters.
        board: the ironing board used by scenes that ask for one.
        iron_size: the iron's size (x, y, z) in metres: where its pose sits over the sole.
        iron_clearance: the lowest the iron's sole goes above the board (m): over the
            layers of a flat shirt (it does not touch the cloth, see ``load``).
        drop_height: height of the canonical mesh's back layer at load.
        table_thickness: the table slab's thickness (m).
        table_friction: the table's lateral friction; Bullet multiplies it with the
            cloth's, and at 0.5 x 0.5 one pulled sleeve dragged the far half of a flat
            shirt 6.6 cm (1.0 x 1.0: 0.3 cm, measured), which no real shirt on a table does.
            The cloth's own friction also acts cloth on cloth, and at 1.0 four-layer folds
            blew up: 0.8 x 1.25.
        lift_out_of_solids: put vertices left inside the table or board on its top
            whenever the world is rebuilt (``out_of_solids``). Off: it cured fold table
            task 26, whose state threw vertices at every rebuild, but that table's first
            21 tasks then folded 13 times against 18 without it (session 22). A motion
            lifts them itself when such a state faults (``SimMotion._lift_sunk_vertices``).
    """

    time_step: float = 1.0 / 240.0
    table_half: tuple[float, float] = (0.8, 0.7)
    material: Material = field(default_factory=Material)
    board: IroningBoard = field(default_factory=IroningBoard)
    iron_size: tuple[float, float, float] = (0.16, 0.09, 0.05)
    iron_clearance: float = 0.03
    drop_height: float = 0.012
    table_thickness: float = 1.0
    table_friction: float = 1.25
    lift_out_of_solids: bool = False

    def __post_init__(self) -> None:
        if not 0 < self.time_step <= 1.0 / 240.0:
            raise SettingError(("time_step",), f"expected a step in (0, 1/240] s (larger explodes), "
                                               f"got {self.time_step!r}")
        for name in ("table_half", "iron_size"):
            if any(not v > 0 for v in getattr(self, name)):
                raise SettingError((name,), f"expected sizes > 0 (m), got {getattr(self, name)!r}")


class SimWorld:
    """One pybullet DIRECT client holding the table, one garment and the grippers."""

    def __init__(self, config: WorldConfig | None = None) -> None:
        import pybullet as p

        self.p = p
        self.config = config or WorldConfig()
        self.client = p.connect(p.DIRECT)
        self.garment: Garment | None = None
        self.body: int | None = None
        self.scene = "table"
        self.grippers: dict[str, int] = {}
        self.anchors: dict[str, list[int]] = {"left": [], "right": []}
        self.grasped: dict[str, np.ndarray] = {}
        self.iron: int | None = None
        self.board: int | None = None
        self.has_board = False
        self.steps = 0
        self._dt = self.config.time_step

    # ------------------------------------------------------------------------ build
    def load(self, garment: Garment, positions: np.ndarray | None = None, scene: str = "table") -> None:
        """(Re)build the world with ``garment`` at its canonical mesh, then set ``positions``.

        The soft body is always loaded from the canonical mesh (spring rest lengths come
        from the loaded geometry) and moved afterwards, so every state shares the rest
        shape. Rebuilding also zeroes the velocities (pybullet cannot set them).
        """
        p, cfg = self.p, self.config
        if scene not in ("table", "ironing"):
            raise ValueError(f"unknown scene {scene!r} (known: table, ironing)")
        # A fresh physics client per load: resetSimulation leaves deformable-world state
        # behind, and a reused world grew slow (7 s -> over 14 min for one task) and
        # blew up where a fresh one did not (measured); connecting costs milliseconds.
        p.disconnect(physicsClientId=self.client)
        self.client = cid = p.connect(p.DIRECT)
        p.resetSimulation(p.RESET_USE_DEFORMABLE_WORLD, physicsClientId=cid)
        p.setGravity(0, 0, -9.81, physicsClientId=cid)
        p.setPhysicsEngineParameter(sparseSdfVoxelSize=0.25, physicsClientId=cid)
        p.setTimeStep(cfg.time_step, physicsClientId=cid)
        self._dt = cfg.time_step
        hx, hy = cfg.table_half
        # A thick slab: falling cloth tunnelled through a 10 cm table top (measured).
        th = cfg.table_thickness
        table_shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[hx, hy, th / 2], physicsClientId=cid)
        self.table = p.createMultiBody(0, table_shape, basePosition=[0, 0, -th / 2], physicsClientId=cid)
        p.changeDynamics(self.table, -1, lateralFriction=cfg.table_friction, physicsClientId=cid)
        self.scene = scene
        self.board = self.iron = None
        self.has_board = scene == "ironing"
        if self.has_board and cfg.board.height > 0:
            b = cfg.board
            shape = p.createCollisionShape(
                p.GEOM_BOX, halfExtents=[b.size[0] / 2, b.size[1] / 2, b.height / 2], physicsClientId=cid
            )
            self.board = p.createMultiBody(
                0, shape, basePosition=[b.center[0], b.center[1], b.height / 2], physicsClientId=cid
            )
        if self.has_board:
            # A pose without a collision shape: the iron passes over the cloth. pybullet's
            # cloth cannot take a pressing box: a teleported one blew a funnelled shirt up
            # mid-stroke (the folds stand 5-8 cm), and one with mass on a force-limited hold
            # passed or blew up by the force chosen (2, 5, 30 N, measured).
            self.iron = p.createMultiBody(0, -1, basePosition=[0, 0, 1.5], physicsClientId=cid)
        # pybullet loads soft bodies from files only; the file goes as soon as it is read,
        # so a killed process (a Ray worker) leaves nothing behind in /tmp.
        with tempfile.NamedTemporaryFile("w", prefix="funnels_garment_", suffix=".obj", delete=False) as f:
            f.write(garment.to_obj())
        m = cfg.material
        try:
            self.body = p.loadSoftBody(
                f.name,
                basePosition=[0, 0, cfg.drop_height],
                scale=1.0,
                mass=m.mass,
                useNeoHookean=0,
                useBendingSprings=1,
                useMassSpring=1,
                springElasticStiffness=m.elastic_stiffness,
                springDampingStiffness=m.damping_stiffness,
                springDampingAllDirections=0,
                springBendingStiffness=m.bending_stiffness,
                useSelfCollision=int(m.self_collision),
                frictionCoeff=m.friction if scene == "table" else m.ironing_friction,
                collisionMargin=m.collision_margin,
                repulsionStiffness=m.repulsion_stiffness,
                physicsClientId=cid,
            )
        finally:
            os.unlink(f.name)
        self.garment = garment
        self.grippers = {
            a: p.createMultiBody(0, -1, -1, basePosition=[0, 0, 2.0], physicsClientId=cid) for a in ("left", "right")
        }
        self.anchors = {"left": [], "right": []}
        self.grasped = {}
        n = self.vertices().shape[0]
        if n != garment.n_vertices:  # pybullet would merge duplicate vertices: never silently
            raise RuntimeError(f"pybullet loaded {n} vertices for a {garment.n_vertices}-vertex mesh")
        if positions is not None:
            self.set_vertices(self.out_of_solids(positions) if self.config.lift_out_of_solids else positions)

    def out_of_solids(self, positions: np.ndarray) -> np.ndarray:
        """``positions`` with every vertex inside the table (or the board) moved up onto its
        top. The solver leaves a vertex a few cm inside now and then; a world rebuilt with
        it there threw other vertices 0.2-0.7 m in its first step, and every later action
        from that state failed (3 of 3 reloads, fold table task 26; 0 of 3 with it lifted)."""
        v = np.array(positions, dtype=np.float64)
        cfg = self.config
        hx, hy = cfg.table_half
        boxes = [((-hx, hx), (-hy, hy), -cfg.table_thickness, 0.0)]
        if self.board is not None:
            b = cfg.board
            boxes.append(((b.center[0] - b.size[0] / 2, b.center[0] + b.size[0] / 2),
                          (b.center[1] - b.size[1] / 2, b.center[1] + b.size[1] / 2), 0.0, b.height))
        for (x0, x1), (y0, y1), bottom, top in boxes:
            inside = ((v[:, 0] > x0) & (v[:, 0] < x1) & (v[:, 1] > y0) & (v[:, 1] < y1)
                      & (v[:, 2] > bottom) & (v[:, 2] < top))
            v[inside, 2] = top
        return v

    # ----------------------------------------------------------------------- state
    def vertices(self) -> np.ndarray:
        """Current vertex positions (N, 3), in the garment's vertex order."""
        _, v = self.p.getMeshData(
            self.body, -1, flags=self.p.MESH_DATA_SIMULATION_MESH, physicsClientId=self.client
        )
        return np.asarray(v, dtype=np.float64)

    def set_vertices(self, positions: np.ndarray) -> None:
        """Set vertex positions exactly (velocities are left as they are)."""
        pos = np.asarray(positions, dtype=np.float64)
        if pos.shape != (self.garment.n_vertices, 3):
            raise ValueError(f"positions must be ({self.garment.n_vertices}, 3), got {pos.shape}")
        # (passing flags=MESH_DATA_SIMULATION_MESH makes pybullet 3.2.7 refuse the call)
        self.p.resetMeshData(self.body, vertices=pos.tolist(), physicsClientId=self.client)

    def step(self, substeps: int = 1) -> None:
        """Advance one ``time_step``, in ``substeps`` equal physics steps."""
        dt = self.config.time_step / substeps
        if dt != self._dt:
            self.p.setTimeStep(dt, physicsClientId=self.client)
            self._dt = dt
        for _ in range(substeps):
            self.p.stepSimulation(physicsClientId=self.client)
        self.steps += 1

    # -------------------------------------------------------------------- grippers
    def move_gripper(self, arm: str, position: np.ndarray) -> None:
        self.p.resetBasePositionAndOrientation(
            self.grippers[arm], list(map(float, position)), [0, 0, 0, 1], physicsClientId=self.client
        )

    def grasp(self, arm: str, point: np.ndarray, radius: float = 0.02, fallback: float = 0.04) -> int:
        """Anchor every vertex within ``radius`` of ``point`` to ``arm``'s gripper.

        If none is that close, the nearest vertex within ``fallback`` is taken (the
        vertex spacing is ~3 cm, so a point inside a triangle can be 2 cm from all three
        corners). Returns how many vertices were grasped (0: missed).
        """
        self.release(arm)
        point = np.asarray(point, dtype=np.float64)
        v = self.vertices()
        d = np.linalg.norm(v - point, axis=1)
        ids = np.flatnonzero(d <= radius)
        if len(ids) == 0 and d.min() <= fallback:
            ids = np.array([int(d.argmin())])
        self.move_gripper(arm, point)
        self.anchors[arm] = [
            self.p.createSoftBodyAnchor(self.body, int(i), self.grippers[arm], -1, physicsClientId=self.client)
            for i in ids
        ]
        if len(ids):
            self.grasped[arm] = ids
        return len(ids)

    def release(self, arm: str) -> None:
        for c in self.anchors.get(arm, []):
            self.p.removeConstraint(c, physicsClientId=self.client)
        self.anchors[arm] = []
        self.grasped.pop(arm, None)

    def release_all(self) -> None:
        for arm in list(self.anchors):
            self.release(arm)

    def holding(self) -> bool:
        return any(self.anchors.values())

    # ------------------------------------------------------------------------ iron
    def set_iron(self, sole_center: np.ndarray | None, yaw: float = 0.0) -> None:
        """Place the iron with its sole centred at ``sole_center`` (None: park it away)."""
        if self.iron is None:
            return
        if sole_center is None:
            pos = [0.0, 0.0, 1.5]
        else:
            pos = [float(sole_center[0]), float(sole_center[1]), float(sole_center[2]) + self.config.iron_size[2] / 2]
        quat = self.p.getQuaternionFromEuler([0, 0, yaw])
        self.p.resetBasePositionAndOrientation(self.iron, pos, quat, physicsClientId=self.client)

    def board_top(self) -> float:
        return self.config.board.height if self.has_board else 0.0

    def close(self) -> None:
        try:
            self.p.disconnect(physicsClientId=self.client)
        except Exception:  # already disconnected
            pass


def rest_edge_lengths(garment: Garment) -> tuple[np.ndarray, np.ndarray]:
    """Unique mesh edges (E, 2) and their canonical lengths (E,), for stretch checks."""
    t = garment.triangles
    e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    e = np.unique(e, axis=0)
    v = garment.vertices
    return e, np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)


def yaw_matrix(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
