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

Contacts for the GP: per pad in contact, the force-weighted mean contact point on the object
and the mean contact normal. PyBullet's ``contactNormalOnB`` points from the object (body B)
towards the pad (body A), i.e. it already is the object's outward normal that
:func:`torch_gpis.sensing.tactile` expects.

getContactPoints fields used: 5 positionOnA, 6 positionOnB, 7 contactNormalOnB, 9 normalForce.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as pb
import torch

from torch_gpis.sim.scene import Scene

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
        points: Force-weighted mean contact point on the object `(B, 6, 3)` (0 without contact).
        normals: Mean outward object normal at the contact `(B, 6, 3)` (0 without contact).
        mask: `(B, 6)` bool, True where the pad touches the object.
        contacts: Number of contact points between the whole hand and the object `(B,)`.
        hand_force: Summed normal force of all hand-object contacts, pads or not `(B,)`, N.
    """

    pressure: torch.Tensor
    force: torch.Tensor
    cells: torch.Tensor
    points: torch.Tensor
    normals: torch.Tensor
    mask: torch.Tensor
    contacts: torch.Tensor
    hand_force: torch.Tensor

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
    sizes = []
    for link in scene.pad_links:
        data = pb.getCollisionShapeData(scene.robot_id, link, physicsClientId=scene.client)
        dims = sorted(data[0][3], reverse=True)
        sizes.append((float(dims[0]), float(dims[1])))
    return sizes


def read_tactile(scene: Scene, cells: tuple[int, int] = (5, 3)) -> TactileReading:
    """Read the six pads of one scene.

    Args:
        scene: The scene.
        cells: ``(rows, cols)`` of each pad's cell map (rows along the pad's longer side).

    Returns:
        A :class:`TactileReading` with batch size 1 (float64).
    """
    if not hasattr(scene, "_pad_sizes"):
        scene._pad_sizes = pad_geometry(scene)
    rows, cols = cells
    n = len(scene.pad_links)
    pressure, force = np.zeros(n), np.zeros(n)
    cell = np.zeros((n, rows, cols))
    points, normals, mask = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n, dtype=bool)
    if not hasattr(scene, "_pad_parent"):
        scene._pad_parent = [
            pb.getJointInfo(scene.robot_id, link, physicsClientId=scene.client)[16]
            for link in scene.pad_links
        ]
    hand = pb.getContactPoints(scene.robot_id, scene.object_id, physicsClientId=scene.client)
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
        points[i] = (fn[:, None] * on_b).sum(0) / force[i]
        nv = (fn[:, None] * nrm).sum(0)
        normals[i] = nv / max(np.linalg.norm(nv), 1e-12)
        mask[i] = True
        # Cell map: contact points in the pad frame; the pad's longer side is its x axis.
        local = (np.array([c[5] for c in cps]) - origin) @ rot
        dims = pb.getCollisionShapeData(scene.robot_id, link, physicsClientId=scene.client)[0][3]
        long_axis = int(np.argmax(dims[:2]))
        u = local[:, long_axis] / length + 0.5
        v = local[:, 1 - long_axis] / width + 0.5
        r = np.clip((u * rows).astype(int), 0, rows - 1)
        k = np.clip((v * cols).astype(int), 0, cols - 1)
        np.add.at(cell[i], (r, k), fn / (length * width / (rows * cols)))

    def t(a, dtype=torch.float64):
        return torch.as_tensor(a, dtype=dtype).unsqueeze(0)

    return TactileReading(
        pressure=t(pressure),
        force=t(force),
        cells=t(cell),
        points=t(points),
        normals=t(normals),
        mask=t(mask, torch.bool),
        contacts=torch.tensor([len(hand)]),
        hand_force=torch.tensor([sum(c[9] for c in hand)], dtype=torch.float64),
    )
