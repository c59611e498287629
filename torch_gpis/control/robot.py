"""The robot: URDF -> batched forward kinematics and Jacobians (via pytorch-kinematics).

The arm-and-hand URDF (``urdf/lwa_sdh.urdf``) has 15 revolute joints, one of which
(``f2_knuckle_joint``) mimics the knuckle with multiplier -1. pytorch-kinematics ignores URDF
``<mimic>`` tags, so :class:`Robot` reads them itself and exposes the ``Q = 14`` *independent*
joints: the URDF joint vector is ``theta = q @ C.T + c0`` with the coupling matrix ``C``
`(15, 14)` and offset ``c0`` `(15,)`, and every Jacobian is taken with respect to ``q`` (the
chain rule ``J_q = J_theta @ C``).

pytorch-kinematics parses the URDF (static offsets, axes, parents, limits) and remains the
reference (:meth:`Robot.frames`); the per-step kinematics run on a :class:`KinematicTree`
built from its chain: the tree reduced to its revolute joints with every fixed transform folded
in, so one call of :meth:`Robot.kinematics` is one Rodrigues formula for all joints, one 4x4
product per moving frame and one batched product for all tracked points. Jacobians come from
the joint *twists* (world axis ``z_j`` through ``o_j``, Plücker coordinates
``(z_j, o_j x z_j)``): ``dp/dq_j = z_j x (p - o_j)`` and ``dz/dq_j = z_j x z`` (the formula of
``SerialChain.jacobian``), masked by which joints are ancestors of the point's link.
:func:`point_rows` forms any weighted combination ``c^T dp/dq + d^T dz/dq`` (a task
variable's Jacobian row) with one matmul, without materialising the point Jacobians.

A *tracked point* is a link frame plus a fixed offset in that frame; its "z axis" is the frame's
z axis (the contact normal for ``*_tip`` and ``*_pad`` frames, the palm normal for ``palm``).

dtype and device: the chain is parsed once and converted once per (dtype, device) pair that a
call uses (memoised), and so are the tree and the constant buffers (limits, coupling, radii, the
home posture, the tracked points' frames and offsets: :class:`RobotBuffers`), so kinematics
follow the dtype and device of ``q`` and a call on a dtype and device seen before copies no
constant. pytorch-kinematics parses URDF numbers in float32, so link offsets carry float32
rounding (~1e-8 m) even in float64; the kinematics are still exactly consistent in float64
(derivatives check to 1e-9).
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import pytorch_kinematics as pk
import torch
from pytorch_kinematics.urdf_parser_py.urdf import URDF

from torch_gpis._validation import check_finite, check_floating
from torch_gpis.errors import InputDataError, ShapeError


#: The repository's robot description.
def default_urdf_path() -> Path:
    """Path of the shipped robot URDF (package data ``torch_gpis.urdf``, top-level ``urdf/``).

    Found with :mod:`importlib.resources`, so it is the same file in a checkout, an editable
    install and a wheel install.
    """
    ref = resources.files("torch_gpis.urdf").joinpath("lwa_sdh.urdf")
    return Path(str(ref))  # installed packages are directories on disk (no zip imports)


DEFAULT_URDF = default_urdf_path()

FINGERS = ("f1", "f2", "f3")
TIPS = tuple(f"{f}_tip" for f in FINGERS)
PADS = tuple(f"{f}_{p}_pad" for f in FINGERS for p in ("proximal", "distal"))


@dataclass(frozen=True)
class TrackedPoint:
    """A point rigidly attached to a link.

    Attributes:
        name: Name used to look the point up.
        frame: URDF link (pytorch-kinematics frame) it is attached to.
        offset: Position in that link's frame, metres.
        radius: Radius of the sphere the point stands for in collision checks, metres.
    """

    name: str
    frame: str
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 0.0


def default_points() -> tuple[TrackedPoint, ...]:
    """The points the controller needs: palm, tips, pads and collision probes of the hand.

    Probes are spheres on the palm corners, knuckles, finger joints, finger backs and the wrist;
    they stand for the hand in the table and object collision terms.
    """
    pts = [TrackedPoint("palm", "palm_center")]
    pts += [TrackedPoint(t, t, radius=0.002) for t in TIPS]
    pts += [TrackedPoint(p, p, radius=0.002) for p in PADS]
    # Palm corners on the finger-base plane and at the flange (palm box is 0.1 x 0.1 x 0.075).
    for i, (x, y) in enumerate(((0.05, 0.05), (0.05, -0.05), (-0.05, 0.05), (-0.05, -0.05))):
        pts.append(TrackedPoint(f"palm_corner_{i}", "palm_link", (x, y, 0.075), 0.005))
        pts.append(TrackedPoint(f"palm_base_{i}", "palm_link", (x, y, 0.0), 0.005))
    pts.append(TrackedPoint("wrist", "arm_7_link", (0.0, 0.0, 0.0), 0.045))
    for f in FINGERS:
        pts.append(TrackedPoint(f"{f}_knuckle", f"{f}_knuckle_link", (0.0, 0.0, 0.01), 0.016))
        pts.append(TrackedPoint(f"{f}_middle", f"{f}_distal_link", (0.0, 0.0, 0.0), 0.010))
        pts.append(
            TrackedPoint(f"{f}_proximal_back", f"{f}_proximal_link", (-0.01, 0, 0.045), 0.005)
        )
        pts.append(TrackedPoint(f"{f}_end", f"{f}_distal_link", (0.0, 0.0, 0.066), 0.011))
    return tuple(pts)


@dataclass
class Kinematics:
    """Batched kinematics of the tracked points at one configuration.

    Attributes:
        pos: Positions `(B, K, 3)` in the world frame.
        z: Unit z axes `(B, K, 3)` of the points' frames.
        jac_pos: Position Jacobians `(B, K, 3, Q)` with respect to the independent joints.
        jac_z: z-axis Jacobians `(B, K, 3, Q)`.
        frames: ``pos`` and ``z`` stacked component-major, `(B, 2, 3, K)` (``pos`` is
            ``frames[:, 0].mT``): one gather serves both, and the components are contiguous
            slabs (PyTorch's CPU kernels are slow on short strided inner dimensions); None on
            the autograd path.
        twist: Plücker coordinates ``(z_j, o_j x z_j)`` of the ``J`` URDF joint axes in the
            world frame, `(B, 6, J)`, in :attr:`KinematicTree.order`; None on the autograd path.
    """

    pos: torch.Tensor
    z: torch.Tensor
    jac_pos: torch.Tensor | None = None
    jac_z: torch.Tensor | None = None
    frames: torch.Tensor | None = None
    twist: torch.Tensor | None = None


@dataclass(frozen=True)
class RobotBuffers:
    """The robot's constant tensors on one dtype and device (see :meth:`Robot.buffers`).

    Shared by every call on that dtype and device: read them, never modify them in place.

    Attributes:
        lower: Lower joint limits `(Q,)`.
        upper: Upper joint limits `(Q,)`.
        coupling: Coupling matrix `(15, Q)`.
        offset: Coupling offset `(15,)`.
        radius: Collision radii of the tracked points `(K,)`.
        home: The start posture `(Q,)` (:meth:`Robot.home`).
        point_frame: Chain frame index of every tracked point `(K,)` (int64).
        point_offset: Offset of every tracked point in its frame `(K, 3)`.
        jac_points: Tracked point of every Jacobian row `(6K,)` (int64).
        jac_cd: Weights ``c`` and ``d`` of every Jacobian row, `(2, 3, 6K)`.
        segments: Frame index pairs of :meth:`Robot.skeleton`'s segments `(S, 2)` (int64).
    """

    lower: torch.Tensor
    upper: torch.Tensor
    coupling: torch.Tensor
    offset: torch.Tensor
    radius: torch.Tensor
    home: torch.Tensor
    point_frame: torch.Tensor
    point_offset: torch.Tensor
    jac_points: torch.Tensor
    jac_cd: torch.Tensor
    segments: torch.Tensor


def cross(a: torch.Tensor, b: torch.Tensor, dim: int) -> torch.Tensor:
    """Cross product along ``dim`` of component-major tensors (components as whole slabs).

    Few vectors: ``torch.linalg.cross`` (one kernel). Many: component-wise on the slabs, where
    PyTorch's per-vector CPU kernel, striding over the slabs, is the slower one.
    """
    if a.numel() <= 6144:  # 2048 vectors: the cross-over point of the two on one CPU thread
        return torch.linalg.cross(a, b, dim=dim)
    a0, a1, a2 = a.unbind(dim)
    b0, b1, b2 = b.unbind(dim)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim)


def _skew4(axis: torch.Tensor) -> torch.Tensor:
    """`(J, 3)` unit axes -> `(J, 4, 4)` homogeneous cross-product matrices ``[a]_x``."""
    k = torch.zeros(axis.shape[0], 4, 4, dtype=axis.dtype)
    x, y, z = axis.unbind(-1)
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -z, y, -x
    k[:, 1, 0], k[:, 2, 0], k[:, 2, 1] = z, -y, x
    return k


@dataclass
class KinematicTree:
    """The URDF tree reduced to its revolute joints, with every fixed transform folded in.

    Built once from pytorch-kinematics' chain (its static offsets, axes and parents). The world
    transform of moving frame ``i`` (URDF joint ``order[i]``) is
    ``T_i = T_parent[i] @ (P_i + sin(theta) PK_i + (1 - cos(theta)) PK2_i)``, i.e.
    ``T_parent @ P_i @ Rot(axis_i, theta)`` by Rodrigues' formula, where ``P_i`` is the product
    of the fixed offsets since the nearest moving ancestor. A tracked point is
    ``T_m @ hp`` and its z axis ``T_m @ hz`` for its nearest moving ancestor-or-self ``m``.

    Attributes:
        order: URDF joint index of each moving frame, parents before children (`J` entries).
        parent: Index (into ``order``) of each moving frame's moving parent, or -1 (world).
        P, PK, PK2: `(J, 4, 4)` constant parts of the local transforms.
        axis_h: `(J, 2, 4)` homogeneous joint axis ``[a, 0]`` and origin ``[0, 0, 0, 1]``.
        point_frame: Moving frame of each tracked point (`K`,), ``J`` for the world.
        point_h: `(K, 2, 4)` the point ``[offset, 1]`` and its z axis ``[e_z, 0]`` in that frame.
        mask: `(K, J)` 1 where moving frame ``j`` is an ancestor-or-self of point ``k``'s frame.
        coupling: `(J, Q)` rows of the coupling matrix in ``order``; ``offset`` `(J,)` likewise.
    """

    order: list[int]
    parent: list[int]
    P: torch.Tensor
    PK: torch.Tensor
    PK2: torch.Tensor
    axis_h: torch.Tensor
    point_frame: list[int]
    point_h: torch.Tensor
    mask: torch.Tensor
    coupling: torch.Tensor
    offset: torch.Tensor

    def to(self, dtype: torch.dtype, device: torch.device) -> KinematicTree:
        """A copy with every tensor on ``dtype``/``device``."""
        kw = {}
        for k, v in self.__dict__.items():
            kw[k] = v.to(dtype=dtype, device=device) if torch.is_tensor(v) else v
        return KinematicTree(**kw)


def build_tree(
    chain: pk.Chain,
    point_frames: list[int],
    point_offsets: torch.Tensor,
    coupling: torch.Tensor,
    offset: torch.Tensor,
) -> KinematicTree:
    """Reduce pytorch-kinematics' ``chain`` to a :class:`KinematicTree` (float64, CPU).

    Args:
        chain: The parsed chain (any dtype; its constants are read in float64).
        point_frames: Chain frame index of each tracked point.
        point_offsets: `(K, 3)` offsets of the points in their frames.
        coupling: `(n_urdf, Q)` coupling matrix.
        offset: `(n_urdf,)` coupling offset.
    """
    types = chain.joint_type_indices.tolist()
    if any(t == 2 for t in types):
        raise InputDataError("prismatic joints are not supported by the robot's kinematics")
    static = chain._static_offsets.to(torch.float64)
    parents = chain._direct_parent_idx.tolist()
    joint_of = chain.joint_indices.tolist()
    n_frames = len(parents)
    # Frames in depth order, so that every parent is handled before its children.
    depth = [0] * n_frames
    for f in range(n_frames):
        p, d = parents[f], 0
        while p >= 0:
            p, d = parents[p], d + 1
        depth[f] = d
    frames = sorted(range(n_frames), key=lambda f: (depth[f], f))
    moving = [f for f in frames if types[f] == 1]
    slot = {f: i for i, f in enumerate(moving)}
    anc = [-1] * n_frames  # nearest moving strict ancestor (chain frame index) or -1
    rel = [torch.eye(4, dtype=torch.float64) for _ in range(n_frames)]
    for f in frames:
        p = parents[f]
        if p < 0:
            anc[f], rel[f] = -1, static[f]
        elif types[p] == 1:
            anc[f], rel[f] = p, static[f]
        else:
            anc[f], rel[f] = anc[p], rel[p] @ static[f]
    order = [joint_of[f] for f in moving]
    axes = chain.axes.to(torch.float64)[order]
    P = torch.stack([rel[f] for f in moving])
    K = _skew4(axes)
    axis_h = torch.zeros(len(moving), 2, 4, dtype=torch.float64)
    axis_h[:, 0, :3] = axes
    axis_h[:, 1, 3] = 1.0
    pf, ph = [], torch.zeros(len(point_frames), 2, 4, dtype=torch.float64)
    ez = torch.tensor([0.0, 0.0, 1.0, 0.0], dtype=torch.float64)
    for k, f in enumerate(point_frames):
        m, F = (f, torch.eye(4, dtype=torch.float64)) if types[f] == 1 else (anc[f], rel[f])
        pf.append(slot[m] if m >= 0 else len(moving))
        ph[k, 0] = F @ torch.cat([point_offsets[k].to(torch.float64), ez.new_ones(1)])
        ph[k, 1] = F @ ez
    mask = torch.zeros(len(point_frames), len(moving), dtype=torch.float64)
    for k, m in enumerate(pf):
        while m < len(moving) and m >= 0:
            mask[k, m] = 1.0
            m = slot[anc[moving[m]]] if anc[moving[m]] >= 0 else -1
    return KinematicTree(
        order=order,
        parent=[slot[anc[f]] if anc[f] >= 0 else -1 for f in moving],
        P=P,
        PK=P @ K,
        PK2=P @ K @ K,
        axis_h=axis_h,
        point_frame=pf,
        point_h=ph,
        mask=mask,
        coupling=coupling[order],
        offset=offset[order],
    )


def point_rows(
    kin: Kinematics, mask: torch.Tensor, frames: torch.Tensor, cd: torch.Tensor
) -> torch.Tensor:
    """Rows ``c^T dp/dtheta + d^T dz/dtheta`` of the Jacobians of tracked points.

    With joint twists ``(z_j, m_j = o_j x z_j)``: ``dp/dtheta_j = z_j x p + m_j`` and
    ``dz/dtheta_j = z_j x z``, so the row is ``z_j . (p x c + z x d) + m_j . c``: one cross
    product per row and one matmul with the twists, never a full `(3, J)` Jacobian per point.

    Args:
        kin: Kinematics with ``twist`` `(B, 6, J)`.
        mask: `(N, J)` ancestor mask of each row's point.
        frames: `(B, 2, 3, N)` position and z axis of each row's point (component-major).
        cd: `(B, 2, 3, N)`: weights ``c`` of the position and ``d`` of the z axis.

    Returns:
        `(B, N, J)` rows with respect to the URDF joints (in :attr:`KinematicTree.order`).
    """
    x = cross(frames, cd, 2)
    u = x[:, 0] + x[:, 1]  # p x c + z x d, (B, 3, N)
    w = torch.cat([u, cd[:, 0]], 1)  # (B, 6, N)
    return torch.matmul(w.mT, kin.twist).mul_(mask)


def _read_urdf(path: Path) -> str:
    try:
        text = path.read_text()
    except OSError as exc:
        raise FileNotFoundError(f"cannot read the robot URDF at {str(path)!r}: {exc}") from exc
    if "<robot" not in text:
        raise InputDataError(f"{str(path)!r} is not a URDF file (no <robot> element)")
    return text


class Robot:
    """Batched kinematics of the arm-and-hand robot with coupled (mimic) joints.

    Args:
        urdf_path: URDF to load; default the shipped ``lwa_sdh.urdf`` (:func:`default_urdf_path`).
        points: Tracked points; defaults to :func:`default_points`.

    Attributes:
        joint_names: The ``Q`` independent joint names (URDF order, mimic joints left out).
        urdf_joint_names: All movable URDF joint names in pytorch-kinematics' order.
        point_names: Names of the ``K`` tracked points, in output order.
        radius: Collision radius of every tracked point, `(K,)` (float64, CPU; see :meth:`radii`;
            read-only: the per-device copies are memoised on first use).
    """

    def __init__(
        self,
        urdf_path: str | Path | None = None,
        points: tuple[TrackedPoint, ...] | None = None,
    ) -> None:
        path = Path(urdf_path) if urdf_path is not None else DEFAULT_URDF
        text = _read_urdf(path)
        try:
            chain = pk.build_chain_from_urdf(text)
            parsed = URDF.from_xml_string(text)
        except Exception as exc:  # the parsers raise assorted types on broken XML
            raise InputDataError(f"cannot parse the robot URDF at {str(path)!r}: {exc}") from exc
        self.urdf_path = path
        self._chains: dict[tuple[torch.dtype, torch.device], pk.Chain] = {}
        names = chain.get_joint_parameter_names()
        self.urdf_joint_names: list[str] = list(names)

        mimic = {j.name: j.mimic for j in parsed.joints if j.mimic is not None}
        self.joint_names: list[str] = [n for n in names if n not in mimic]
        coupling = torch.zeros(len(names), len(self.joint_names), dtype=torch.float64)
        offset = torch.zeros(len(names), dtype=torch.float64)
        for r, n in enumerate(names):
            if n in mimic:
                m = mimic[n]
                if m.joint not in self.joint_names:
                    raise InputDataError(
                        f"{str(path)!r}: joint {n!r} mimics {m.joint!r}, which is not an "
                        "independent movable joint"
                    )
                coupling[r, self.joint_names.index(m.joint)] = (
                    1.0 if m.multiplier is None else m.multiplier
                )
                offset[r] = 0.0 if m.offset is None else m.offset
            else:
                coupling[r, self.joint_names.index(n)] = 1.0
        self._coupling, self._offset = coupling, offset

        low, high = chain.get_joint_limits()
        idx = [names.index(n) for n in self.joint_names]
        self._lower = torch.tensor(low, dtype=torch.float64)[idx]
        self._upper = torch.tensor(high, dtype=torch.float64)[idx]

        self.points = tuple(points) if points is not None else default_points()
        self.point_names = [p.name for p in self.points]
        frames = chain.frame_to_idx
        for p in self.points:
            if p.frame not in frames:
                raise InputDataError(f"tracked point {p.name!r}: no link {p.frame!r} in {path}")
        self._point_frame = torch.tensor([frames[p.frame] for p in self.points])
        self._point_offset = torch.tensor([p.offset for p in self.points], dtype=torch.float64)
        self.radius = torch.tensor([p.radius for p in self.points], dtype=torch.float64)

        self._tree = build_tree(
            chain, self._point_frame.tolist(), self._point_offset, coupling, offset
        )
        self._trees: dict[tuple[torch.dtype, torch.device], KinematicTree] = {}
        self._chains[(torch.float32, torch.device("cpu"))] = chain
        # Full Jacobians as rows of point_rows: per point, 3 position rows then 3 z-axis rows.
        n = len(self.points)
        self._jac_points = torch.arange(n).repeat_interleave(6)
        eye = torch.eye(3, dtype=torch.float64)
        self._jac_cd = torch.stack(
            [torch.cat([eye, torch.zeros_like(eye)]), torch.cat([torch.zeros_like(eye), eye])], 1
        ).repeat(n, 1, 1)  # (6K, 2, 3): c and d of each row
        self._home = self._home_posture()
        pairs = [(int(p[-2]), int(p[-1])) for p in chain.parents_indices if len(p) > 1]
        self._segments = torch.tensor(pairs, dtype=torch.long).reshape(-1, 2)
        self._buffers: dict[tuple[torch.dtype, torch.device], RobotBuffers] = {}

    # ----------------------------------------------------------------------------- helpers
    @property
    def n_joints(self) -> int:
        """Number ``Q`` of independent joints."""
        return len(self.joint_names)

    def index(self, *names: str) -> list[int]:
        """Indices of tracked points by name."""
        try:
            return [self.point_names.index(n) for n in names]
        except ValueError as exc:
            raise KeyError(f"unknown tracked point; known: {self.point_names}") from exc

    def joint_index(self, name: str) -> int:
        """Index of an independent joint by name."""
        return self.joint_names.index(name)

    def buffers(self, like: torch.Tensor) -> RobotBuffers:
        """The constant tensors on ``like``'s dtype/device, converted once and memoised.

        Args:
            like: A floating tensor whose dtype and device the buffers take.

        Returns:
            The :class:`RobotBuffers` of that dtype and device (shared: do not modify).
        """
        key = (like.dtype, like.device)
        b = self._buffers.get(key)
        if b is None:
            check_floating("like", like)
            dev = like.device
            b = RobotBuffers(
                lower=self._lower.to(like),
                upper=self._upper.to(like),
                coupling=self._coupling.to(like),
                offset=self._offset.to(like),
                radius=self.radius.to(like),
                home=self._home.to(like),
                point_frame=self._point_frame.to(dev),
                point_offset=self._point_offset.to(like),
                jac_points=self._jac_points.to(dev),
                jac_cd=self._jac_cd.to(like).permute(1, 2, 0),
                segments=self._segments.to(dev),
            )
            self._buffers[key] = b
        return b

    def limits(self, like: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Lower and upper joint limits, each `(Q,)`, on ``like``'s dtype/device.

        Without ``like``: fresh float64 CPU copies. With it: the memoised buffers of
        :meth:`buffers` (shared, do not modify in place).
        """
        if like is None:
            return self._lower.clone(), self._upper.clone()
        b = self.buffers(like)
        return b.lower, b.upper

    def coupling(self, like: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Coupling matrix `(15, Q)` and offset `(15,)` with ``theta = q @ C.T + c0``.

        Without ``like``: fresh float64 CPU copies; with it, the shared memoised buffers.
        """
        if like is None:
            return self._coupling.clone(), self._offset.clone()
        b = self.buffers(like)
        return b.coupling, b.offset

    def radii(self, like: torch.Tensor) -> torch.Tensor:
        """Collision radii `(K,)` on ``like``'s dtype/device (shared memoised buffer)."""
        return self.buffers(like).radius

    def home(self, batch: int | None = None, like: torch.Tensor | None = None) -> torch.Tensor:
        """The start posture: arm bent over the table edge, palm down, hand half open.

        Returns:
            A fresh `(Q,)` or, with ``batch``, `(B, Q)` (float64 CPU unless ``like`` is given).
        """
        q = self._home if like is None else self.buffers(like).home
        return q.clone() if batch is None else q.expand(batch, -1).clone()

    def _home_posture(self) -> torch.Tensor:
        """:meth:`home`'s posture `(Q,)`, float64 CPU (built once)."""
        q = torch.zeros(self.n_joints, dtype=torch.float64)
        arm = {"arm_2_joint": 0.5, "arm_4_joint": 1.2, "arm_6_joint": 1.3}
        hand = {"knuckle_joint": torch.pi / 3}
        for f in FINGERS:
            hand[f"{f}_proximal_joint"] = -0.2
            hand[f"{f}_distal_joint"] = 0.3
        for n, v in {**arm, **hand}.items():
            q[self.joint_index(n)] = v
        return q

    def to_urdf(self, q: torch.Tensor) -> torch.Tensor:
        """Independent joints `(B, Q)` -> all URDF joints `(B, 15)` (mimic joints filled in)."""
        c, c0 = self.coupling(q)
        return q @ c.T + c0

    def _chain(self, dtype: torch.dtype, device: torch.device) -> pk.Chain:
        key = (dtype, torch.device(device))
        if key not in self._chains:
            # Parse again rather than moving a shared chain: Chain.to() mutates in place.
            chain = pk.build_chain_from_urdf(self.urdf_path.read_text())
            self._chains[key] = chain.to(dtype=dtype, device=device)
        return self._chains[key]

    def _check(self, q: torch.Tensor) -> torch.Tensor:
        check_floating("q", q)
        if q.dim() != 2 or q.shape[-1] != self.n_joints:
            raise ShapeError(f"`q` must have shape (B, Q={self.n_joints}), got {tuple(q.shape)}")
        check_finite("q", q)
        return q

    def skeleton(self, q: torch.Tensor) -> torch.Tensor:
        """Segments from every frame's origin to its parent's, for drawing.

        Args:
            q: Independent joints `(B, Q)`.

        Returns:
            `(B, S, 2, 3)` segment end points (world frame).
        """
        T = self.frames(q)[..., :3, 3]  # (F, B, 3)
        idx = self.buffers(q).segments
        return torch.stack([T[idx[:, 0]], T[idx[:, 1]]], dim=-2).transpose(0, 1)

    # ------------------------------------------------------------------------------ kinematics
    def frames(self, q: torch.Tensor, *, autograd: bool = False) -> torch.Tensor:
        """World transforms of every tree frame.

        Args:
            q: Independent joints `(B, Q)`.
            autograd: Differentiate through plain autograd (supports higher derivatives) rather
                than pytorch-kinematics' first-order analytical backward.

        Returns:
            `(F, B, 4, 4)` transforms in pytorch-kinematics' frame order.
        """
        q = self._check(q)
        chain = self._chain(q.dtype, q.device)
        return chain.forward_kinematics_tensor(self.to_urdf(q), analytical_grad=not autograd)

    def tree(self, like: torch.Tensor) -> KinematicTree:
        """The reduced kinematic tree on ``like``'s dtype/device (memoised)."""
        key = (like.dtype, like.device)
        if key not in self._trees:
            t = self._tree.to(like.dtype, like.device)
            t.P = t.P.unsqueeze(1)  # (J, 1, 4, 4): broadcasts over the batch
            t.PK, t.PK2 = t.PK.unsqueeze(1), t.PK2.unsqueeze(1)
            t.point_h = torch.cat([t.axis_h, t.point_h])  # joints first, then points
            self._trees[key] = t
        return self._trees[key]

    def kinematics(self, q: torch.Tensor, check: bool = True) -> Kinematics:
        """Tracked points, their z axes and the joint twists, without Jacobians.

        The forward kinematics of :class:`KinematicTree`: one Rodrigues formula for all joints,
        one matmul per moving frame, one batched product for all points and joint axes.

        Args:
            q: Independent joints `(B, Q)`.
            check: Validate ``q`` (shape, dtype, finite values).

        Returns:
            :class:`Kinematics` with ``pos``, ``z``, ``frames`` and ``twist`` set.
        """
        if check:
            q = self._check(q)
        t = self.tree(q)
        theta = torch.addmm(t.offset, q, t.coupling.T).T[..., None, None]  # (J, B, 1, 1)
        local = torch.addcmul(t.P, theta.sin(), t.PK)
        local = torch.addcmul(local, 1.0 - theta.cos(), t.PK2)  # (J, B, 4, 4)
        world: list[torch.Tensor] = []
        for m, p in zip(local.unbind(0), t.parent, strict=True):
            world.append(m if p < 0 else world[p] @ m)
        n_j = len(world)
        if n_j in t.point_frame:  # a point fixed to the world
            world.append(torch.eye(4, dtype=q.dtype, device=q.device).expand_as(world[0]))
        g = torch.stack(world[:n_j] + [world[i] for i in t.point_frame], 1)  # (B, J + K, 4, 4)
        w = t.point_h @ g[..., :3, :].mT  # (B, J + K, 2, 3): [axis, origin] / [point, z axis]
        w = w.permute(0, 2, 3, 1).contiguous()  # component-major (B, 2, 3, J + K)
        z_j, o_j = w[:, 0, :, :n_j], w[:, 1, :, :n_j]
        frames = w[..., n_j:]
        twist = torch.cat([z_j, cross(o_j, z_j, 1)], 1)  # (B, 6, J)
        return Kinematics(frames[:, 0].mT, frames[:, 1].mT, frames=frames, twist=twist)

    def forward(
        self, q: torch.Tensor, *, jacobian: bool = True, autograd: bool = False
    ) -> Kinematics:
        """Positions, z axes and (optionally) their Jacobians for all tracked points.

        Args:
            q: Independent joints `(B, Q)`.
            jacobian: Also compute the Jacobians `(B, K, 3, Q)`.
            autograd: Take positions and z axes from pytorch-kinematics' FK with plain autograd
                (see :meth:`frames`), to differentiate them; Jacobians still come from
                :meth:`kinematics`.

        Returns:
            A :class:`Kinematics` with ``pos``/``z`` `(B, K, 3)` and, if asked, Jacobians.
        """
        q = self._check(q)
        kin = self.kinematics(q.detach() if autograd else q, check=False)
        if jacobian:
            t, n_k, b = self.tree(q), len(self.points), self.buffers(q)
            idx = b.jac_points
            cd = b.jac_cd.expand(q.shape[0], -1, -1, -1)
            rows = point_rows(kin, t.mask[idx], kin.frames[..., idx], cd)
            jac = (rows @ t.coupling).unflatten(1, (n_k, 2, 3))  # (B, K, 2, 3, Q)
            kin.jac_pos, kin.jac_z = jac[:, :, 0], jac[:, :, 1]
        if autograd:
            T = self.frames(q, autograd=True)
            b = self.buffers(q)
            tp = T[b.point_frame]  # (K, B, 4, 4)
            rot, trans = tp[..., :3, :3], tp[..., :3, 3]
            off = b.point_offset[:, None, :, None]
            kin.pos = (trans + (rot @ off).squeeze(-1)).transpose(0, 1)
            kin.z = rot[..., :, 2].transpose(0, 1)
            kin.frames = kin.twist = None
        return kin
