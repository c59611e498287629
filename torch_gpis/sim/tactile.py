"""Simulated tactile pads: pressure per pad, a coarse cell map and contacts as GP observations.

Each of the six pads (``control.robot.PADS``: proximal and distal pad of every finger) is a
thin box on the phalanx's inner face. Its *pressure* is the sum of the normal forces of all
PyBullet contact points between that pad and the object, divided by the pad's area (the two
larger sides of its collision box, read from PyBullet, not hard-coded): Pa. Contacts on the
phalanx's inner face next to the pad (at most :data:`INNER_FACE` below the pad's surface and
pushing along its normal) are counted with the pad: in the URDF the distal pad ends 3 mm
before the fingertip point, which is exactly where the reach controller touches the object,
and the real SDH's sensor matrices cover the fingertip. The *cell map*
bins the same forces by where they act on the pad (``cells`` rows along the pad's length,
columns across it), as the SDH's tactile matrices do, each cell's force over its area.

Contacts for the GP come from the pad model alone (what the SDH's matrices and joint encoders
give a real robot), never from the simulator's contact geometry:

* *location*: the pressure-weighted centroid of the cell centres, on the pad's outer face,
  mapped to the world by the pad's link pose. That pose is the forward kinematics of the
  measured joint angles (PyBullet's link state is exactly that computation; nothing of the
  object enters it). The sensor reaches past the pad to the ends of the phalanx's inner face,
  as the SDH's matrices cover the fingertip: a contact beyond an end of the pad falls in an
  *end cell* there (its centre halfway between the pad's end and the phalanx's, on the
  phalanx's face). Most fingertip contacts are there: the reach puts the fingertip point,
  3 mm past the pad and 8 mm short of the phalanx's end, on the surface, so the phalanx's end
  corner touches first (``scripts/pad_model_error.py`` on development episodes: about half the
  contacts, which the pad's last row placed 15-16 mm away). Its noise (:data:`PAD_POINT_STD`)
  is the cells' quantisation (``pitch / sqrt(12)``, 2.9-3.5 mm for 10-12 mm rows) plus the
  spread within an end cell.
* *normal*: the object's outward normal at the contact is the negated pad normal (a pressed pad
  lies flat against the surface); its noise (:data:`PAD_NORMAL_STD`) covers a curved surface,
  an edge or the phalanx's corner touching at an angle, measured against PyBullet's contact
  normals.

Both enter the GP as observation covariance (:func:`tactile_observations`). PyBullet's exact
force-weighted contact point and contact normal are kept in the reading (``contact_points``,
``contact_normals``) only as a diagnostic, to measure the pad model's error.

getContactPoints fields used: 5 positionOnA, 6 positionOnB, 7 contactNormalOnB, 9 normalForce.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as pb
import torch

from torch_gpis.sensing import tactile
from torch_gpis.sim.scene import Scene

#: Location noise of a pad contact (metres, isotropic): cell quantisation plus fingertip offset.
PAD_POINT_STD = 0.004
#: Noise per component of the unit normal a pad reports (its own surface normal): the RMS
#: per-component error against PyBullet's contact normals over 168 contacts of 20 development
#: episodes was 0.27-0.34 (0.15 before it was measured).
PAD_NORMAL_STD = 0.3

#: Depth below a pad's surface (metres) down to which contacts on its phalanx still count: the
#: pad is 2 mm thick on the phalanx's inner face.
INNER_FACE = 0.003


@dataclass
class TactileReading:
    """What the six pads of ``B`` hands feel at one instant.

    Attributes:
        pressure: Pad pressures `(B, 6)`, Pa.
        force: Summed normal force per pad `(B, 6)`, N.
        cells: Cell pressures `(B, 6, rows, cols)`, Pa.
        points: Pad-model contact location `(B, 6, 3)`: pressure-weighted cell centroid on the
            pad surface, world frame (0 without contact).
        normals: Pad-model outward object normal `(B, 6, 3)`: the negated pad normal (0
            without contact).
        mask: `(B, 6)` bool, True where the pad touches the object.
        contacts: Number of contact points between the whole hand and the object `(B,)`.
        hand_force: Summed normal force of all hand-object contacts, pads or not `(B,)`, N
            (simulator diagnostic: no sensor of the hand measures it).
        contact_points: Diagnostic: PyBullet's force-weighted contact point `(B, 6, 3)`.
        contact_normals: Diagnostic: PyBullet's mean contact normal `(B, 6, 3)`.
    """

    pressure: torch.Tensor
    force: torch.Tensor
    cells: torch.Tensor
    points: torch.Tensor
    normals: torch.Tensor
    mask: torch.Tensor
    contacts: torch.Tensor
    hand_force: torch.Tensor
    contact_points: torch.Tensor
    contact_normals: torch.Tensor

    @staticmethod
    def stack(readings: list[TactileReading]) -> TactileReading:
        """Concatenate single-hand readings `(1, ...)` into one batch `(B, ...)`."""
        return TactileReading(
            **{k: torch.cat([getattr(r, k) for r in readings]) for k in readings[0].__dict__}
        )

    def finger_pressure(self) -> torch.Tensor:
        """Largest pad pressure per finger `(B, 3)` (pads come two per finger)."""
        return self.pressure.reshape(*self.pressure.shape[:-1], 3, 2).amax(-1)


def pad_geometry(scene: Scene) -> list[tuple[float, float]]:
    """Pad sizes ``(length, width)`` (metres) from PyBullet's collision shapes, pad order."""
    return _pad_sizes(_pad_boxes(scene))


def _pad_sizes(boxes: list[tuple[float, float, float]]) -> list[tuple[float, float]]:
    """``(length, width)`` of each pad box: its two larger extents."""
    sizes = []
    for dims in boxes:
        dims = sorted(dims, reverse=True)
        sizes.append((float(dims[0]), float(dims[1])))
    return sizes


def _box_corners(scene: Scene, link: int, frame_link: int) -> np.ndarray:
    """Corners `(8, 3)` of ``link``'s collision box in ``frame_link``'s URDF frame."""
    c = scene.client
    shape = pb.getCollisionShapeData(scene.robot_id, link, physicsClientId=c)[0]
    half = np.array(shape[3]) / 2
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
    # the collision frame is given relative to the link's inertial frame
    s = pb.getLinkState(scene.robot_id, link, computeForwardKinematics=True, physicsClientId=c)
    pos, orn = pb.multiplyTransforms(s[0], s[1], shape[5], shape[6])
    rot = np.array(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
    world = corners @ rot.T + np.array(pos)
    f = pb.getLinkState(scene.robot_id, frame_link, computeForwardKinematics=True,
                        physicsClientId=c)  # fmt: skip
    frot = np.array(pb.getMatrixFromQuaternion(f[5])).reshape(3, 3)
    return (world - np.array(f[4])) @ frot


def _sensor_layout(scene: Scene, parents: list[int]) -> list[dict]:
    """Per pad, in its link frame: its outer face's height and the end cells past its ends.

    Keys: ``face``, the pad's outer face (``z``); ``lo`` and ``hi``, the centres along the
    pad's long axis of the end cells past its negative and positive ends, halfway from the
    pad's end to the phalanx's (None where the phalanx stops at the pad); ``depth``, the
    phalanx's inner face (``z``), where the end cells lie. The pad is fixed to its phalanx, so
    one computation per scene serves every reading.
    """
    out = []
    for link, parent, dims in zip(scene.pad_links, parents, scene._pad_boxes, strict=True):
        pad = _box_corners(scene, link, link)
        phal = _box_corners(scene, parent, link)
        axis = int(np.argmax(dims[:2]))
        p_lo, p_hi = pad[:, axis].min(), pad[:, axis].max()
        f_lo, f_hi = phal[:, axis].min(), phal[:, axis].max()
        out.append({
            "face": float(pad[:, 2].max()),
            "depth": float(phal[:, 2].max()),
            "lo": float((p_lo + f_lo) / 2) if f_lo < p_lo - 1e-4 else None,
            "hi": float((p_hi + f_hi) / 2) if f_hi > p_hi + 1e-4 else None,
        })  # fmt: skip
    return out


def _pad_boxes(scene: Scene) -> list[tuple[float, float, float]]:
    """The pads' collision box extents `(x, y, z)` in their link frames, pad order."""
    return [
        pb.getCollisionShapeData(scene.robot_id, link, physicsClientId=scene.client)[0][3]
        for link in scene.pad_links
    ]


#: The float64 fields of a reading and their shapes after ``(B, 6)`` (``cells`` added per call).
_FIELDS = {"pressure": (), "force": (), "points": (3,), "normals": (3,),
           "contact_points": (3,), "contact_normals": (3,)}  # fmt: skip


def read_tactile(
    scene: Scene, cells: tuple[int, int] = (5, 3), hand: tuple | None = None
) -> TactileReading:
    """Read the six pads of one scene.

    Args:
        scene: The scene.
        cells: ``(rows, cols)`` of each pad's cell map (rows along the pad's longer side).
        hand: PyBullet's robot-object contact points of this instant, if the caller has
            queried them already (``getContactPoints(robot, object)``); else queried here.

    Returns:
        A :class:`TactileReading` with batch size 1 (float64).
    """
    if not hasattr(scene, "_pad_boxes"):
        scene._pad_boxes = _pad_boxes(scene)
        scene._pad_sizes = _pad_sizes(scene._pad_boxes)
    rows, cols = cells
    n = len(scene.pad_links)
    # Built with the batch dimension and handed to torch without a copy: a reading is taken
    # every tick of every world, and ten tensor conversions were most of its cost.
    out = {k: np.zeros((1, n, *shape)) for k, shape in _FIELDS.items()}
    out["cells"] = np.zeros((1, n, rows, cols))
    mask_b = np.zeros((1, n), dtype=bool)
    pressure, force, cell = out["pressure"][0], out["force"][0], out["cells"][0]
    points, normals, mask = out["points"][0], out["normals"][0], mask_b[0]
    exact_p, exact_n = out["contact_points"][0], out["contact_normals"][0]
    if not hasattr(scene, "_pad_parent"):
        scene._pad_parent = [
            pb.getJointInfo(scene.robot_id, link, physicsClientId=scene.client)[16]
            for link in scene.pad_links
        ]
    if not hasattr(scene, "_sensor_layout"):
        scene._sensor_layout = _sensor_layout(scene, scene._pad_parent)
    if hand is None:
        hand = pb.getContactPoints(scene.robot_id, scene.object_id,
                                   physicsClientId=scene.client)  # fmt: skip
    for i, link in enumerate(scene.pad_links):
        if not any(c[3] in (link, scene._pad_parent[i]) for c in hand):
            continue  # no contact on this pad or its phalanx: skip the link-state query
        s = pb.getLinkState(scene.robot_id, link, computeForwardKinematics=True,
                            physicsClientId=scene.client)  # fmt: skip
        rot = np.array(pb.getMatrixFromQuaternion(s[5])).reshape(3, 3)
        origin = np.array(s[4])
        cps = [c for c in hand if c[3] == link and c[9] > 0]
        # Contacts on the phalanx's inner face (within INNER_FACE below the pad's surface,
        # pressing along the pad normal) count too: the URDF's pads stop short of the
        # fingertip point, where the controller makes the contact.
        for c in hand:
            if c[3] == scene._pad_parent[i] and c[9] > 0:
                height = float((np.array(c[5]) - origin) @ rot[:, 2])
                if height >= -INNER_FACE and float(np.dot(c[7], rot[:, 2])) < -0.5:
                    cps.append(c)
        if not cps:
            continue
        length, width = scene._pad_sizes[i]
        fn = np.array([c[9] for c in cps])
        on_b = np.array([c[6] for c in cps])
        nrm = np.array([c[7] for c in cps])
        force[i] = fn.sum()
        pressure[i] = force[i] / (length * width)
        exact_p[i] = (fn[:, None] * on_b).sum(0) / force[i]
        nv = (fn[:, None] * nrm).sum(0)
        exact_n[i] = nv / max(np.linalg.norm(nv), 1e-12)
        mask[i] = True
        # Cell map: contact points in the pad frame; the pad's longer side is its x axis.
        local = (np.array([c[5] for c in cps]) - origin) @ rot
        dims = scene._pad_boxes[i]
        long_axis = int(np.argmax(dims[:2]))
        u = local[:, long_axis] / length + 0.5
        v = local[:, 1 - long_axis] / width + 0.5
        # np.minimum/np.maximum, not np.clip: the same integers, without clip's dtype checks
        r = np.minimum(np.maximum((u * rows).astype(int), 0), rows - 1)
        k = np.minimum(np.maximum((v * cols).astype(int), 0), cols - 1)
        np.add.at(cell[i], (r, k), fn / (length * width / (rows * cols)))
        # The pad model: force-weighted centroid of the centres of the cells the contacts fall
        # in: the pad's rows on its outer face, the end cells past its ends on the phalanx's.
        lay = scene._sensor_layout[i]
        uc = ((r + 0.5) / rows - 0.5) * length
        zc = np.full(len(cps), lay["face"])
        for end, beyond in (("lo", u < 0), ("hi", u > 1)):
            if lay[end] is not None and beyond.any():
                uc[beyond], zc[beyond] = lay[end], lay["depth"]
        vc = ((k + 0.5) / cols - 0.5) * width
        w = fn / force[i]
        loc = np.zeros(3)
        loc[long_axis] = float(w @ uc)
        loc[1 - long_axis] = float(w @ vc)
        loc[2] = float(w @ zc)
        points[i] = origin + rot @ loc
        normals[i] = -rot[:, 2]

    return TactileReading(
        **{k: torch.from_numpy(a) for k, a in out.items()},
        mask=torch.from_numpy(mask_b),
        contacts=torch.from_numpy(np.array([len(hand)], dtype=np.int64)),
        hand_force=torch.from_numpy(np.array([sum(c[9] for c in hand)], dtype=np.float64)),
    )


def grasp_contacts(
    reading: TactileReading, exact: bool = False
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The pads' contacts as grasp-quality input (:mod:`torch_gpis.geometry.grasp_quality`).

    Args:
        reading: A :class:`TactileReading` `(B, 6, ...)`.
        exact: Use PyBullet's exact contact points and normals (a simulator diagnostic)
            instead of the pad model.

    Returns:
        Contact points `(B, 6, 3)`, *inward* unit normals `(B, 6, 3)` (the direction the pad
        pushes: the negated outward object normal of either source; 0 without contact) and
        the contact mask `(B, 6)`.
    """
    pts = reading.contact_points if exact else reading.points
    outward = reading.contact_normals if exact else reading.normals
    mask = reading.mask
    inward = torch.where(mask.unsqueeze(-1), -outward, torch.zeros_like(outward))
    return pts, inward, mask


def tactile_observations(reading: TactileReading, mask: torch.Tensor | None = None):
    """The pad-model contacts of a reading as GP observations (documented pad noise).

    Args:
        reading: A :class:`TactileReading` `(B, 6, ...)`.
        mask: Optional `(B, 6)` bool selecting pads (default: every pad in contact).

    Returns:
        :class:`~torch_gpis.sensing.Observations` `(B, 6, 3)` with ``PAD_POINT_STD`` as
        location noise and ``PAD_NORMAL_STD`` as normal noise.
    """
    m = reading.mask if mask is None else mask & reading.mask
    nrm = torch.where(m.unsqueeze(-1), reading.normals, torch.zeros_like(reading.normals))
    nrm[..., 2] = torch.where(m, nrm[..., 2], torch.ones_like(nrm[..., 2]))
    return tactile(reading.points, nrm, point_std=PAD_POINT_STD, normal_std=PAD_NORMAL_STD,
                   mask=m)  # fmt: skip
