"""PyBullet scenes: a table, the arm-and-hand robot and one object, one DIRECT client each.

World frame (docs/conventions.md): the arm base at the origin, x pointing at the
table, z up. The table top is at ``table_height`` (default 0, the height of the arm base); the
table spans x in [0.22, 1.02] m, y in [-0.5, 0.5] m, clear of the arm's base.

Reachable region (where objects may be placed, checked by the episode tests and the grasp
benchmark): object centres with x in [0.45, 0.65] m and |y| <= 0.15 m. It is the reach
controller's region (x in [0.40, 0.70], |y| <= 0.20) shrunk by a few centimetres, because a
physical hand also has to clear the object while it closes.

Physics settings and why:

* time step ``1/240`` s (PyBullet's default) with 50 solver iterations (PyBullet's default):
  the phalanges are 2 cm thick and move at most 1 rad/s, i.e. under 0.5 mm per step, so
  nothing tunnels. The solver's iterations are most of a step's cost (a step with the hand
  moving: 0.43 ms at 150; an episode's stepping costs half as much at 50). 150 were used
  first, against a finger motor sinking into a held object; measured on grasp outcomes, 50
  lift as many (docs/episodes.md#throughput: the paper objects and the development set, the
  same episodes at 150 and 50). ``numSubSteps`` stays 0: a smaller step would not change the
  outcome and cost time.
* ``deterministicOverlappingPairs=1`` so that a seeded episode repeats bit for bit.
* Joints are driven by PyBullet's position motors with the URDF's force limits (arm 100 N·m,
  fingers 5 N·m) and velocity limits (1.5 and 1 rad/s). The URDF's knuckle coupling
  (``f2_knuckle_joint`` mimics ``knuckle_joint`` with multiplier -1) is ignored by PyBullet, so
  both joints are commanded explicitly from the one independent knuckle angle
  (:meth:`Scene.command` maps the ``Q = 14`` independent joints through the robot's coupling
  matrix, as :class:`~torch_gpis.control.robot.Robot` does); a gear constraint would add a second
  constraint fighting the motors for no benefit.
* Friction: pads 1.0 (rubber on the SDH's tactile pads), other hand links 0.5, table 0.5,
  objects their own (``ObjectSpec.friction``, default 0.8). The URDF carries no contact
  parameters, so the scene sets them with ``changeDynamics``. Rolling and spinning friction
  are set on the ball so that it comes to rest instead of rolling forever. The pads also get
  torsional (spinning) friction, ``pad_spinning_friction``: a rubber pad pressed on a face
  touches it over a patch, and without it a pinched object swings freely about the pinch axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as pb
import pybullet_data
import torch

from torch_gpis.control.robot import DEFAULT_URDF, PADS, Robot
from torch_gpis.errors import InputDataError

#: The paper's objects (Sec. IV-B): a box, a cylindrical can and a ball. Sizes in metres,
#: masses in kg (a snack box, a food can, a toy ball).
PAPER_OBJECTS: dict[str, dict] = {
    "box": {"size": (0.06, 0.05, 0.10), "mass": 0.20},
    "cylinder": {"size": (0.035, 0.12), "mass": 0.30},
    "ball": {"size": (0.04,), "mass": 0.10},
}
#: Table extent in x and y (metres, world frame).
TABLE_X = (0.22, 1.02)
TABLE_Y = (-0.5, 0.5)
#: Region of object centres the robot can grasp (x range, y range), metres.
REACHABLE_X = (0.45, 0.65)
REACHABLE_Y = (-0.15, 0.15)
TABLE_THICKNESS = 0.04
#: How far an object's base may lie below the table top and still count as on the table
#: (metres; Bullet's contacts let a resting body sink by millimetres).
ON_TABLE_TOLERANCE = 0.02


def on_table(position, table_height: float) -> bool:
    """Whether an object's base ``position`` `(3,)` is over the table and not below its top.

    False for an object that fell off the table or through it (a body thinner than Bullet's
    contact margin can).
    """
    x, y, z = (float(v) for v in position[:3])
    over = TABLE_X[0] <= x <= TABLE_X[1] and TABLE_Y[0] <= y <= TABLE_Y[1]
    return over and z >= table_height - ON_TABLE_TOLERANCE


@dataclass
class ObjectSpec:
    """An object placed upright on the table.

    Attributes:
        kind: ``"box"``, ``"cylinder"``, ``"ball"`` or a path to a ``.urdf``, ``.obj`` or
            ``.stl`` file (a relative path is also looked up in ``pybullet_data``).
        position: Centre ``(x, y)`` on the table, metres; the height follows from the size.
        yaw: Rotation about z, radians.
        size: Box ``(x, y, z)`` side lengths, cylinder ``(radius, height)``, ball ``(radius,)``;
            default the paper object's. For a mesh: a uniform scale ``(s,)``.
        mass: kg (default the paper object's; 0.2 kg for a mesh; a URDF keeps its own).
        friction: Lateral friction coefficient.
    """

    kind: str = "box"
    position: tuple[float, float] = (0.55, 0.0)
    yaw: float = 0.0
    size: tuple[float, ...] | None = None
    mass: float | None = None
    friction: float = 0.8

    def __post_init__(self) -> None:
        if len(self.position) != 2 or not all(math.isfinite(v) for v in self.position):
            raise InputDataError(f"`position` must be two finite numbers, got {self.position!r}")
        if not math.isfinite(self.yaw):
            raise InputDataError(f"`yaw` must be finite, got {self.yaw!r}")
        if self.is_primitive:
            size = PAPER_OBJECTS[self.kind]["size"] if self.size is None else tuple(self.size)
            if len(size) != len(PAPER_OBJECTS[self.kind]["size"]) or min(size) <= 0:
                raise InputDataError(
                    f"`size` of a {self.kind} must be {len(PAPER_OBJECTS[self.kind]['size'])} "
                    f"positive numbers, got {size!r}"
                )
            self.size = tuple(float(s) for s in size)
            if self.mass is None:
                self.mass = PAPER_OBJECTS[self.kind]["mass"]
        elif self.resolve_path() is None:
            raise InputDataError(
                f"`kind` must be box, cylinder, ball or an existing .urdf/.obj/.stl file, got "
                f"{self.kind!r}"
            )
        if self.mass is not None and not self.mass > 0:
            raise InputDataError(f"`mass` must be > 0, got {self.mass!r}")
        if not self.friction >= 0:
            raise InputDataError(f"`friction` must be >= 0, got {self.friction!r}")

    @property
    def is_primitive(self) -> bool:
        """Whether this is one of the paper's parametric objects."""
        return self.kind in PAPER_OBJECTS

    def resolve_path(self) -> Path | None:
        """The object file, looked up as given and then in ``pybullet_data``; None if missing."""
        for p in (Path(self.kind), Path(pybullet_data.getDataPath()) / self.kind):
            if p.is_file() and p.suffix.lower() in (".urdf", ".obj", ".stl"):
                return p
        return None

    @property
    def height(self) -> float:
        """Height of a primitive (metres)."""
        if self.kind == "box":
            return self.size[2]
        if self.kind == "cylinder":
            return self.size[1]
        return 2 * self.size[0]


@dataclass
class SceneConfig:
    """Simulation settings (see the module notes for the choices).

    Attributes:
        table_height: Height of the table top (world z, metres).
        time_step: Physics time step (s).
        solver_iterations: Constraint solver iterations per step.
        pad_friction: Lateral friction of the tactile pads.
        pad_spinning_friction: Torsional friction of the pads (metres: the torque about the
            contact normal a pad resists per newton of normal force, PyBullet's
            ``spinningFriction``; PyBullet combines it with the object's lateral friction).
            A rubber pad pressed on a face touches it over a patch, not at a point; a point
            contact lets a pinched object swing freely about the axis through the pinch.
            0.003 times the default object's 0.8 is the torsional friction (2/3) mu a of a
            uniformly pressed disc of radius a = 4.5 mm (docs/episodes.md: measured on the
            tall box).
        hand_friction: Lateral friction of the other robot links.
        table_friction: Lateral friction of the table.
        position_gain: Position-motor gain (PyBullet's ``positionGain``).
        gravity: Gravity along -z (m/s^2).
        settle_time: The object falls onto the table and settles at least this long (s)
            before anything looks at it.
        max_settle_time: ... and at most this long: an object dropped in an unstable pose
            tips over and rocks for a second or more (a robot looks at an object at rest).
        rest_speed: Largest speed of the object's origin (m/s) that counts as at rest.
        rest_spin: Largest angular speed (rad/s) that counts as at rest.
    """

    table_height: float = 0.0
    time_step: float = 1.0 / 240.0
    solver_iterations: int = 50
    pad_friction: float = 1.0
    pad_spinning_friction: float = 0.003
    hand_friction: float = 0.5
    table_friction: float = 0.5
    position_gain: float = 0.3
    gravity: float = 9.81
    settle_time: float = 0.25
    max_settle_time: float = 3.0
    rest_speed: float = 0.002
    rest_spin: float = 0.02


#: DIRECT clients of closed scenes, for the next scene of this process: connecting and
#: disconnecting cost about 25 ms, a tenth of a parametric episode's non-stepping time, and
#: every scene resets its world first (the same physics bit for bit, tests/sim/test_scene.py).
_FREE_CLIENTS: list[int] = []
#: At most this many are kept (a batch of B slots uses B at a time).
MAX_FREE_CLIENTS = 64


def _direct_client() -> int:
    """A DIRECT client: a free one that is still connected, else a new one."""
    while _FREE_CLIENTS:
        c = _FREE_CLIENTS.pop()
        if pb.isConnected(c):
            return c
    return pb.connect(pb.DIRECT)


def _quat_yaw(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


class Scene:
    """One PyBullet world (its own client) with the table, the robot and an object.

    Args:
        obj: The object to place.
        config: Simulation settings.
        robot: Kinematics whose joint order :meth:`command` and :meth:`joint_positions` use
            (default a new :class:`~torch_gpis.control.robot.Robot` of ``urdf_path``).
        urdf_path: Robot URDF (default the shipped ``lwa_sdh.urdf``).
        gui: Open a GUI window instead of a DIRECT client.

    Attributes:
        client: The PyBullet client id.
        robot_id, table_id, object_id: Body ids.
        joint_ids: PyBullet joint index of every URDF joint in ``robot.urdf_joint_names`` order.
        link_ids: Link name -> PyBullet link index.
        pad_links: PyBullet link indices of the six tactile pads (``robot.PADS`` order).
        object_start: The object's position `(3,)` and quaternion `(4,)` after settling.
        settled_on_table: Whether it came to rest on the table (:func:`on_table`); an object
            too large for the table rolls off it, one thinner than Bullet's contact margin
            falls through it.
    """

    def __init__(
        self,
        obj: ObjectSpec,
        config: SceneConfig | None = None,
        robot: Robot | None = None,
        urdf_path: str | Path | None = None,
        gui: bool = False,
    ) -> None:
        self.obj = obj
        self.config = config if config is not None else SceneConfig()
        self.robot = robot if robot is not None else Robot(urdf_path)
        path = Path(urdf_path) if urdf_path is not None else self.robot.urdf_path or DEFAULT_URDF
        self._gui = gui
        self.client = pb.connect(pb.GUI) if gui else _direct_client()
        if self.client < 0:
            raise RuntimeError("PyBullet could not connect (is a GUI already open?)")
        try:
            self._build(path)
        except Exception:
            self.close()
            raise

    # ------------------------------------------------------------------------------- building
    def _call(self, fn, *args, **kwargs):
        return fn(*args, **kwargs, physicsClientId=self.client)

    def _build(self, urdf: Path) -> None:
        cfg, c = self.config, self.client
        pb.resetSimulation(physicsClientId=c)
        pb.setPhysicsEngineParameter(
            fixedTimeStep=cfg.time_step,
            numSolverIterations=cfg.solver_iterations,
            deterministicOverlappingPairs=1,
            physicsClientId=c,
        )
        pb.setGravity(0, 0, -cfg.gravity, physicsClientId=c)
        self.robot_id = self._call(
            pb.loadURDF, str(urdf), useFixedBase=True, flags=pb.URDF_USE_INERTIA_FROM_FILE
        )
        names, links = {}, {}
        for j in range(self._call(pb.getNumJoints, self.robot_id)):
            info = self._call(pb.getJointInfo, self.robot_id, j)
            names[info[1].decode()] = j
            links[info[12].decode()] = j
        self.link_ids = links
        try:
            self.joint_ids = [names[n] for n in self.robot.urdf_joint_names]
            self.pad_links = [links[p] for p in PADS]
        except KeyError as exc:
            raise InputDataError(f"the robot URDF lacks joint or link {exc}") from exc
        c, _ = self.robot.coupling()
        # Each independent joint is read from the URDF joint it maps to with coefficient 1.
        self._independent_rows = [int((c[:, k] == 1).nonzero()[0]) for k in range(c.shape[1])]
        info = [self._call(pb.getJointInfo, self.robot_id, j) for j in self.joint_ids]
        self.max_force = [float(i[10]) for i in info]
        self.max_velocity = [float(i[11]) for i in info]
        self._gains = [cfg.position_gain] * len(self.joint_ids)
        for j, v in zip(self.joint_ids, self.max_velocity, strict=True):
            self._call(pb.changeDynamics, self.robot_id, j, maxJointVelocity=v)
        for j in range(-1, self._call(pb.getNumJoints, self.robot_id)):
            if j in self.pad_links:
                self._call(pb.changeDynamics, self.robot_id, j, lateralFriction=cfg.pad_friction,
                           spinningFriction=cfg.pad_spinning_friction)  # fmt: skip
            else:
                self._call(pb.changeDynamics, self.robot_id, j, lateralFriction=cfg.hand_friction)
        self._build_table()
        self.object_id = self._build_object()
        self.place_robot(self.robot.home(like=torch.zeros((), dtype=torch.float64)))
        self._settle()
        self.object_start = self.object_pose()
        #: False when the object did not come to rest on the table while it settled.
        self.settled_on_table = on_table(self.object_start[0], cfg.table_height)

    def _settle(self) -> None:
        """Step until the object rests on the table (``settle_time`` to ``max_settle_time``)."""
        cfg = self.config
        steps = int(round(cfg.settle_time / cfg.time_step))
        chunk = max(1, int(round(0.05 / cfg.time_step)))
        limit = max(steps, int(round(cfg.max_settle_time / cfg.time_step)))
        done = 0
        while True:
            for _ in range(steps):
                self._call(pb.stepSimulation)
            done += steps
            lin, ang = self._call(pb.getBaseVelocity, self.object_id)
            if np.linalg.norm(lin) <= cfg.rest_speed and np.linalg.norm(ang) <= cfg.rest_spin:
                return
            if done >= limit:
                return
            steps = min(chunk, limit - done)

    def _build_table(self) -> None:
        cfg = self.config
        half = [(TABLE_X[1] - TABLE_X[0]) / 2, (TABLE_Y[1] - TABLE_Y[0]) / 2, TABLE_THICKNESS / 2]
        centre = [sum(TABLE_X) / 2, sum(TABLE_Y) / 2, cfg.table_height - TABLE_THICKNESS / 2]
        col = self._call(pb.createCollisionShape, pb.GEOM_BOX, halfExtents=half)
        vis = self._call(pb.createVisualShape, pb.GEOM_BOX, halfExtents=half,
                         rgbaColor=[0.6, 0.45, 0.3, 1])  # fmt: skip
        self.table_id = self._call(
            pb.createMultiBody, baseMass=0, baseCollisionShapeIndex=col,
            baseVisualShapeIndex=vis, basePosition=centre,
        )  # fmt: skip
        self._call(pb.changeDynamics, self.table_id, -1, lateralFriction=cfg.table_friction)

    def _build_object(self) -> int:
        o, top = self.obj, self.config.table_height
        x, y = o.position
        quat = _quat_yaw(o.yaw)
        colour = {"box": [0.1, 0.7, 0.2, 1], "cylinder": [0.85, 0.1, 0.1, 1]}
        if o.is_primitive:
            if o.kind == "box":
                geom = {"shapeType": pb.GEOM_BOX, "halfExtents": [s / 2 for s in o.size]}
                vgeom = geom
            elif o.kind == "cylinder":
                geom = {"shapeType": pb.GEOM_CYLINDER, "radius": o.size[0], "height": o.size[1]}
                vgeom = {"shapeType": pb.GEOM_CYLINDER, "radius": o.size[0], "length": o.size[1]}
            else:
                geom = {"shapeType": pb.GEOM_SPHERE, "radius": o.size[0]}
                vgeom = geom
            col = self._call(pb.createCollisionShape, **geom)
            vis = self._call(pb.createVisualShape, **vgeom,
                             rgbaColor=colour.get(o.kind, [0.2, 0.3, 0.9, 1]))  # fmt: skip
            body = self._call(
                pb.createMultiBody, baseMass=o.mass, baseCollisionShapeIndex=col,
                baseVisualShapeIndex=vis, basePosition=[x, y, top + o.height / 2 + 1e-4],
                baseOrientation=quat,
            )  # fmt: skip
            if o.kind == "ball":
                self._call(pb.changeDynamics, body, -1, rollingFriction=2e-3,
                           spinningFriction=2e-3)  # fmt: skip
        else:
            path = o.resolve_path()
            try:
                body = self._load_file(path, [x, y, top + 0.5], quat)
            except pb.error as exc:
                # PyBullet's own message names neither the file nor the cause (printed to its
                # log, e.g. a mesh or collision file the URDF names that is not there)
                raise pb.error(f"cannot load the object {o.kind!r} ({path}): {exc}") from exc
            # Drop it onto the table: shift so that its lowest point touches the top.
            lo, _ = self._call(pb.getAABB, body, -1)
            pos, orn = self._call(pb.getBasePositionAndOrientation, body)
            self._call(pb.resetBasePositionAndOrientation, body,
                       [pos[0], pos[1], pos[2] - (lo[2] - top) + 1e-4], orn)  # fmt: skip
        self._call(pb.changeDynamics, body, -1, lateralFriction=o.friction)
        return body

    def _load_file(self, path: Path, position: list[float], quat) -> int:
        """The body of an object file: a URDF as it is, a mesh scaled by ``size``."""
        o = self.obj
        if path.suffix.lower() == ".urdf":
            body = self._call(pb.loadURDF, str(path), basePosition=position,
                              baseOrientation=quat)  # fmt: skip
            if o.mass is not None:
                self._call(pb.changeDynamics, body, -1, mass=o.mass)
            return body
        scale = [o.size[0]] * 3 if o.size else [1.0] * 3
        mesh = {"fileName": str(path), "meshScale": scale}
        # A mesh file's vertices need not surround its origin (pybullet_data's toys/*.obj lie
        # 15-30 cm from it), and the body's frame, its centre of mass, is that origin: the
        # object would rest on the table with its mass far outside it and tumble. So the
        # shapes are shifted to put the centre of the mesh's box at the body's frame.
        probe = self._call(pb.createCollisionShape, pb.GEOM_MESH, **mesh)
        body = self._call(pb.createMultiBody, baseMass=0, baseCollisionShapeIndex=probe)
        lo, hi = self._call(pb.getAABB, body, -1)
        # (the probe's shape stays until the world is reset: PyBullet refuses to remove it)
        self._call(pb.removeBody, body)
        shift = [-(a + b) / 2 for a, b in zip(lo, hi, strict=True)]
        col = self._call(pb.createCollisionShape, pb.GEOM_MESH, collisionFramePosition=shift,
                         **mesh)  # fmt: skip
        vis = self._call(pb.createVisualShape, pb.GEOM_MESH, visualFramePosition=shift,
                         rgbaColor=[0.2, 0.3, 0.9, 1], **mesh)  # fmt: skip
        return self._call(
            pb.createMultiBody, baseMass=o.mass or 0.2, baseCollisionShapeIndex=col,
            baseVisualShapeIndex=vis, basePosition=position, baseOrientation=quat,
        )  # fmt: skip

    # ------------------------------------------------------------------------------ joints
    def _urdf_angles(self, q: torch.Tensor) -> list[float]:
        theta = self.robot.to_urdf(q.reshape(1, -1).to(torch.float64))[0]
        return theta.tolist()

    def reset_robot(self, q: torch.Tensor) -> None:
        """Teleport the robot to independent joints ``q`` `(Q,)` (zero velocity)."""
        for j, a in zip(self.joint_ids, self._urdf_angles(q), strict=True):
            self._call(pb.resetJointState, self.robot_id, j, a, 0.0)

    def place_robot(self, q: torch.Tensor) -> None:
        """Teleport the robot to ``q`` `(Q,)` and hold it there (its position targets)."""
        self.reset_robot(q)
        self.command(q)

    def command(self, q: torch.Tensor) -> None:
        """Position targets: independent joints ``q`` `(Q,)`, coupled joints filled in."""
        self.command_urdf(self._urdf_angles(q))

    def command_urdf(self, angles: list[float]) -> None:
        """Position targets of every URDF joint `(15,)`, ``robot.urdf_joint_names`` order.

        One row of a batch's :meth:`Robot.to_urdf <torch_gpis.control.robot.Robot.to_urdf>`.
        """
        self._call(
            pb.setJointMotorControlArray, self.robot_id, self.joint_ids, pb.POSITION_CONTROL,
            targetPositions=angles, forces=self.max_force, positionGains=self._gains,
        )  # fmt: skip

    def joint_positions(self) -> torch.Tensor:
        """Measured independent joints `(Q,)` float64 (the mimic joint is read, not used)."""
        states = self._call(pb.getJointStates, self.robot_id, self.joint_ids)
        return torch.tensor([states[r][0] for r in self._independent_rows], dtype=torch.float64)

    def step(self, n: int = 1) -> None:
        """Advance the physics ``n`` steps."""
        for _ in range(n):
            self._call(pb.stepSimulation)

    # ------------------------------------------------------------------------------ state
    def link_frame(self, link: str) -> tuple[np.ndarray, np.ndarray]:
        """World position `(3,)` and rotation matrix `(3, 3)` of a URDF link's frame."""
        s = self._call(pb.getLinkState, self.robot_id, self.link_ids[link],
                       computeForwardKinematics=True)  # fmt: skip
        rot = np.array(pb.getMatrixFromQuaternion(s[5])).reshape(3, 3)
        return np.array(s[4]), rot

    def object_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Object position `(3,)` and quaternion `(4,)` (x, y, z, w)."""
        pos, orn = self._call(pb.getBasePositionAndOrientation, self.object_id)
        return np.array(pos), np.array(orn)

    def close(self) -> None:
        """Release the client (safe to call twice).

        A DIRECT client goes to the next scene of this process, which resets its world; this
        scene's calls fail afterwards, as after a disconnect.
        """
        c, self.client = self.client, -1
        try:
            if c < 0 or not pb.isConnected(c):
                return
            if self._gui or len(_FREE_CLIENTS) >= MAX_FREE_CLIENTS:
                pb.disconnect(c)
            else:
                _FREE_CLIENTS.append(c)
        except pb.error:
            pass
