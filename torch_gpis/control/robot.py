"""The robot: URDF -> batched forward kinematics and Jacobians (via pytorch-kinematics).

The arm-and-hand URDF (``urdf/lwa_sdh.urdf``) has 15 revolute joints, one of which
(``f2_knuckle_joint``) mimics the knuckle with multiplier -1. pytorch-kinematics ignores URDF
``<mimic>`` tags, so :class:`Robot` reads them itself and exposes the ``Q = 14`` *independent*
joints: the URDF joint vector is ``theta = q @ C.T + c0`` with the coupling matrix ``C``
`(15, 14)` and offset ``c0`` `(15,)`, and every Jacobian is taken with respect to ``q`` (the
chain rule ``J_q = J_theta @ C``).

One call of :meth:`Robot.forward` runs pytorch-kinematics' batched FK once over the whole tree
(all frames, all ``B`` configurations) and forms the geometric Jacobians of every tracked point
from the joint frames, with the same formula as ``SerialChain.jacobian`` (revolute joint ``j``
with world axis ``z_j`` through ``o_j``: ``dp/dq_j = z_j x (p - o_j)``, ``dz/dq_j = z_j x z``),
masked by which joints are ancestors of the point's link. ``SerialChain`` would need one chain and
one FK pass per finger and cannot follow a mimic joint, hence the tree form.

A *tracked point* is a link frame plus a fixed offset in that frame; its "z axis" is the frame's
z axis (the contact normal for ``*_tip`` and ``*_pad`` frames, the palm normal for ``palm``).

dtype and device: the chain is parsed once and converted once per (dtype, device) pair that a
call uses (memoised), so kinematics follow the dtype and device of ``q``. pytorch-kinematics parses
URDF numbers in float32, so link offsets carry float32 rounding (~1e-8 m) even in float64; the
kinematics are still exactly consistent in float64 (derivatives check to 1e-9).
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
    """

    pos: torch.Tensor
    z: torch.Tensor
    jac_pos: torch.Tensor | None = None
    jac_z: torch.Tensor | None = None


def _cross(a: torch.Tensor, b: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """Cross product along ``dim`` (written out: ``torch.linalg.cross`` is slow on CPU)."""
    a0, a1, a2 = a.unbind(dim)
    b0, b1, b2 = b.unbind(dim)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim)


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
        radius: Collision radius of every tracked point, `(K,)` (float64, CPU; see :meth:`radii`).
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

        # Joint j moves point k iff j's frame is an ancestor of (or is) k's frame.
        n_urdf = len(names)
        dof_frame = torch.zeros(n_urdf, dtype=torch.long)
        for fi, ji in enumerate(chain.joint_indices.tolist()):
            if ji >= 0:
                dof_frame[ji] = fi
        mask = torch.zeros(len(self.points), n_urdf, dtype=torch.float64)
        for k, fi in enumerate(self._point_frame.tolist()):
            ancestors = set(chain.parents_indices[fi].tolist())
            for j in range(n_urdf):
                mask[k, j] = float(int(dof_frame[j]) in ancestors)
        self._dof_frame, self._mask = dof_frame, mask
        self._axes = chain.axes.to(torch.float64)
        self._chains[(torch.float32, torch.device("cpu"))] = chain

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

    def limits(self, like: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Lower and upper joint limits, each `(Q,)`, on ``like``'s dtype/device."""
        if like is None:
            return self._lower.clone(), self._upper.clone()
        return self._lower.to(like), self._upper.to(like)

    def coupling(self, like: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Coupling matrix `(15, Q)` and offset `(15,)` with ``theta = q @ C.T + c0``."""
        if like is None:
            return self._coupling.clone(), self._offset.clone()
        return self._coupling.to(like), self._offset.to(like)

    def radii(self, like: torch.Tensor) -> torch.Tensor:
        """Collision radii `(K,)` on ``like``'s dtype/device."""
        return self.radius.to(like)

    def home(self, batch: int | None = None, like: torch.Tensor | None = None) -> torch.Tensor:
        """The start posture: arm bent over the table edge, palm down, hand half open.

        Returns:
            `(Q,)` or, with ``batch``, `(B, Q)` (float64 CPU unless ``like`` is given).
        """
        q = torch.zeros(self.n_joints, dtype=torch.float64)
        arm = {"arm_2_joint": 0.5, "arm_4_joint": 1.2, "arm_6_joint": 1.3}
        hand = {"knuckle_joint": torch.pi / 3}
        for f in FINGERS:
            hand[f"{f}_proximal_joint"] = -0.2
            hand[f"{f}_distal_joint"] = 0.3
        for n, v in {**arm, **hand}.items():
            q[self.joint_index(n)] = v
        if like is not None:
            q = q.to(like)
        return q if batch is None else q.expand(batch, -1).clone()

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
        chain = self._chain(q.dtype, q.device)
        T = self.frames(q)[..., :3, 3]  # (F, B, 3)
        pairs = [(int(p[-2]), int(p[-1])) for p in chain.parents_indices if len(p) > 1]
        idx = torch.tensor(pairs, device=q.device)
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

    def forward(
        self, q: torch.Tensor, *, jacobian: bool = True, autograd: bool = False
    ) -> Kinematics:
        """Positions, z axes and (optionally) their Jacobians for all tracked points.

        Args:
            q: Independent joints `(B, Q)`.
            jacobian: Also compute the Jacobians `(B, K, 3, Q)`.
            autograd: See :meth:`frames`; needed only to differentiate the outputs.

        Returns:
            A :class:`Kinematics` with ``pos``/``z`` `(B, K, 3)` and, if asked, Jacobians.
        """
        T = self.frames(q, autograd=autograd)
        dev = q.device
        tp = T[self._point_frame.to(dev)]  # (K, B, 4, 4)
        rot, trans = tp[..., :3, :3], tp[..., :3, 3]
        pos_k = trans + (rot @ self._point_offset.to(q)[:, None, :, None]).squeeze(-1)  # (K, B, 3)
        z_k = rot[..., :, 2]
        pos, z = pos_k.transpose(0, 1), z_k.transpose(0, 1)  # (B, K, 3)
        if not jacobian:
            return Kinematics(pos, z)
        td = T[self._dof_frame.to(dev)]  # (J, B, 4, 4), J = URDF joints
        axis = (td[..., :3, :3] @ self._axes.to(q)[:, None, :, None]).squeeze(-1)  # (J, B, 3)
        zo = _cross(axis, td[..., :3, 3], dim=-1)  # z_j x o_j, (J, B, 3)
        # Column q of point k: sum_j w_kjq z_j x (p_k - o_j) with w = ancestor mask * coupling.
        # Contract over j first (one matmul each), then take a single cross product with p_k:
        #   dp/dq = A x p_k - Zo,  dz/dq = A x z_k,  A = sum_j w z_j,  Zo = sum_j w (z_j x o_j).
        c, _ = self.coupling(q)
        w = self._mask.to(q).unsqueeze(-1) * c.unsqueeze(0)  # (K, J, Q)
        n_k, n_b = pos_k.shape[:2]
        wt = w.transpose(1, 2).reshape(-1, w.shape[1])  # (K Q, J)
        a = (wt @ axis.reshape(axis.shape[0], -1)).reshape(n_k, -1, n_b, 3)  # (K, Q, B, 3)
        a_zo = (wt @ zo.reshape(zo.shape[0], -1)).reshape(n_k, -1, n_b, 3)
        a = a.permute(2, 0, 3, 1)  # (B, K, 3, Q)
        jac_pos = _cross(a, pos.unsqueeze(-1), dim=2) - a_zo.permute(2, 0, 3, 1)
        jac_z = _cross(a, z.unsqueeze(-1), dim=2)
        return Kinematics(pos, z, jac_pos, jac_z)
