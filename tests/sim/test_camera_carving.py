"""The camera GP's free space from the depth image: what the camera saw through is not object."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

pytest.importorskip("pybullet")

from torch_gpis.geometry import grid_points, similarity_from_inside  # noqa: E402
from torch_gpis.sim import camera_gp  # noqa: E402
from torch_gpis.sim.camera import CameraConfig, observe  # noqa: E402
from torch_gpis.sim.camera_gp import (  # noqa: E402
    batch_estimates,
    camera_estimate,
    maybe_object,
    seen_free,
)
from torch_gpis.sim.scene import ObjectSpec, Scene  # noqa: E402

D = torch.float64
CAM = replace(CameraConfig(), max_points=0)
# a long, thin bar across the view (15 x 2.5 x 3 cm), turned so that the camera sees its top and
# one long side
BAR = {"center": (0.6, 0.08), "size": (0.15, 0.025, 0.03), "yaw": 0.8}


@pytest.fixture(scope="module")
def bar_view():
    spec = ObjectSpec("box", position=BAR["center"], yaw=BAR["yaw"], size=BAR["size"])
    scene = Scene(spec)
    try:
        obs, frame = observe(scene, CAM, torch.Generator().manual_seed(0))
        body = scene.object_id
    finally:
        scene.close()
    return obs, frame, body


def bar_frame(points: torch.Tensor) -> torch.Tensor:
    """Points `(N, 3)` in the bar's frame (x along it, z up from the table)."""
    c, s = math.cos(BAR["yaw"]), math.sin(BAR["yaw"])
    d = points[:, :2] - torch.tensor(BAR["center"], dtype=D)
    return torch.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], points[:, 2]], -1)


def inside_bar(points: torch.Tensor) -> torch.Tensor:
    local = bar_frame(points)
    half = torch.tensor(BAR["size"], dtype=D) / 2
    return (
        (local[:, 0].abs() < half[0])
        & (local[:, 1].abs() < half[1])
        & (local[:, 2] > 0)
        & (local[:, 2] < 2 * half[2])
    )


def world(local: list[list[float]]) -> torch.Tensor:
    """Bar-frame points to the world."""
    p = torch.tensor(local, dtype=D)
    c, s = math.cos(BAR["yaw"]), math.sin(BAR["yaw"])
    x = c * p[:, 0] - s * p[:, 1] + BAR["center"][0]
    y = s * p[:, 0] + c * p[:, 1] + BAR["center"][1]
    return torch.stack([x, y, p[:, 2]], -1)


def test_seen_free_is_what_the_camera_saw_through(bar_view):
    _, frame, body = bar_view
    eye = torch.tensor(CAM.eye, dtype=D)
    # the side of the bar the camera faces: +y of its frame points towards the eye
    towards = bar_frame(eye[None])[0, 1] > 0
    side = 1.0 if towards else -1.0
    p = world(
        [
            [0.0, 0.0, 0.015],  # inside the bar
            [0.0, 0.0, 0.06],  # 3 cm over its top
            [0.0, side * 0.05, 0.01],  # on the table, 5 cm out on the camera's side
            [0.0, -side * 0.02, 0.005],  # low, just behind it: in its shadow
        ]
    )
    p = torch.cat([p, torch.tensor([[3.0, 0.0, 0.1]], dtype=D)])  # behind the camera
    assert seen_free(p, frame, CAM).tolist() == [False, True, True, False, False]
    # every point of the table's own surface is seen at its depth, not through
    assert not bool(seen_free(world([[0.0, side * 0.05, 0.0]]), frame, CAM)[0])
    # where the object may be: hidden, or seen on the object; not just over the seen table
    q = world(
        [
            [0.0, 0.0, 0.015],  # inside the bar: hidden behind its own front
            [0.0, 0.0, 0.03],  # on its top
            [0.0, -side * 0.02, 0.005],  # in its shadow
            [0.0, side * 0.05, 0.004],  # 4 mm over the seen table: neither
            [0.0, side * 0.05, 0.03],  # seen free
        ]
    )
    assert maybe_object(q, frame, body, CAM).tolist() == [True, True, True, False, False]


def test_estimate_of_a_thin_bar_has_no_lobes_beside_it(bar_view):
    obs, frame, body = bar_view
    est = camera_estimate(obs, frame, body, CAM, 0.0)
    post = batch_estimates([est])
    lo = torch.tensor([0.45, -0.07, 0.0], dtype=D)
    hi = torch.tensor([0.75, 0.23, 0.08], dtype=D)
    grid = grid_points(lo, hi, 40)[0].reshape(-1, 3)
    with torch.no_grad():
        inside = post.mean(grid[None])[0] < 0
    truth = inside_bar(grid)
    sim = float(similarity_from_inside(inside, truth, D))
    # cells claimed inside more than 2 cm beside the bar (its true volume is 1.1e-4 m^3)
    local = bar_frame(grid)
    beside = (local[:, 1].abs() > BAR["size"][1] / 2 + 0.02) & inside
    cell = float(((hi - lo) / 39).prod())
    assert sim > 0.2, sim
    assert float(beside.sum()) * cell < 2e-5, float(beside.sum()) * cell


def test_mirrored_guesses_where_the_camera_saw_through_are_dropped(bar_view, monkeypatch):
    obs, frame, body = bar_view
    eye = torch.tensor(CAM.eye, dtype=D)
    side = 1.0 if bar_frame(eye[None])[0, 1] > 0 else -1.0
    mirror = camera_gp.mirror_completion
    moved = {}

    def onto_the_table(sub, center):
        # every other mirrored point moved out onto the camera's side, 6 cm, 2 cm over the table
        back = mirror(sub, center)
        p = back.points.clone()
        local = bar_frame(p[::2])
        local[:, 1] += side * 0.06
        local[:, 2] = 0.02
        p[::2] = world(local.tolist())
        moved["out"], moved["kept"] = p[::2], p[1::2]
        return replace(back, points=p)

    monkeypatch.setattr(camera_gp, "mirror_completion", onto_the_table)
    est = camera_estimate(obs, frame, body, CAM, 0.0, footprint=False)

    def found(q):  # how many of q `(K, 3)` are among the prior's points
        return int((torch.cdist(q, est.prior_points).min(-1).values < 1e-9).sum())

    assert moved["out"].shape[0] > 50
    assert found(moved["out"]) == 0
    assert found(moved["kept"]) >= 0.95 * moved["kept"].shape[0]
