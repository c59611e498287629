"""Acceptance of the reach-and-grasp controller: rollouts on parametric shapes and GP posteriors."""

from __future__ import annotations

import json

import pytest
import torch

from tests.helpers import gen
from torch_gpis.cli import main
from torch_gpis.control import ReachGraspController
from torch_gpis.control.robot import Robot
from torch_gpis.control.rollout import grasp_metrics, rollout
from torch_gpis.errors import InputDataError
from torch_gpis.experiments.reach import DEFAULT_SIZE, gp_potential, make_shape
from torch_gpis.shapes import Sphere

STEPS = 300  # the fixed step budget
# Object (x, y) on the table, spread over the documented reachable region.
XY = {
    "parametric": [(0.42, -0.15), (0.55, 0.10), (0.68, -0.02), (0.60, 0.18)],
    "gp": [(0.45, -0.10), (0.55, 0.12), (0.66, 0.0)],
}


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


def place(kind: str, xy) -> torch.Tensor:
    size = DEFAULT_SIZE[kind]
    z = {"sphere": size[0], "box": size[-1] / 2, "cylinder": size[-1] / 2}[kind]
    xy = torch.tensor(xy, dtype=torch.float64)
    return torch.cat([xy, torch.full((xy.shape[0], 1), z, dtype=torch.float64)], 1)


def check_grasp(robot, shape, traj):
    m = grasp_metrics(robot, shape, traj.final, table_height=0.0)
    assert bool(traj.converged.all()), traj.steps
    torch.testing.assert_close(
        m["tip_distance"], torch.zeros_like(m["tip_distance"]), atol=5e-3, rtol=0
    )
    assert bool((m["opposition"] < 0.5).all()), m["opposition"]
    # Palm faces the object: its normal within 60 degrees of the inward surface normal.
    assert bool((m["palm_alignment"] > 0.5).all()), m["palm_alignment"]
    assert int(m["joint_limit_violations"].sum()) == 0
    assert bool((m["min_height_above_table"] > 0).all()), m["min_height_above_table"]
    # The whole trajectory stays within the limits too (not only the final posture).
    lo, hi = robot.limits(traj.q)
    assert bool(((traj.q >= lo) & (traj.q <= hi)).all())
    return m


@pytest.mark.parametrize("kind", ["sphere", "box", "cylinder"])
def test_grasp_parametric(robot, kind):
    centre = place(kind, XY["parametric"])
    shape = make_shape(kind, centre, DEFAULT_SIZE[kind], yaw=0.3)
    ctl = ReachGraspController(robot)
    traj = rollout(ctl, shape, robot.home(centre.shape[0]), steps=STEPS)
    check_grasp(robot, shape, traj)
    # It moved from afar: at home every robot's nearest fingertip is 4 cm or more away.
    start = grasp_metrics(robot, shape, traj.q[0])["tip_distance"]
    assert float(start.abs().amax(-1).min()) > 0.04


@pytest.mark.parametrize("kind", ["sphere", "box", "cylinder"])
def test_grasp_gp_posterior(robot, kind):
    centre = place(kind, XY["gp"])
    shape = make_shape(kind, centre, DEFAULT_SIZE[kind], yaw=0.3)
    post, approach = gp_potential(shape, n_points=150, length_scale=0.05, seed=0)
    ctl = ReachGraspController(robot)
    traj = rollout(ctl, post, robot.home(centre.shape[0]), steps=STEPS, approach=approach)
    check_grasp(robot, shape, traj)


def test_batched_equals_single_runs(robot):
    n = 32
    u = torch.rand(n, 2, generator=gen(12), dtype=torch.float64)
    xy = torch.stack([0.42 + 0.26 * u[:, 0], -0.18 + 0.36 * u[:, 1]], -1)
    centre = torch.cat([xy, torch.full((n, 1), 0.04, dtype=torch.float64)], 1)
    ctl = ReachGraspController(robot)
    steps = 20  # far enough to approach the objects and open the hands
    batched = rollout(ctl, Sphere(centre, 0.04), robot.home(n), steps=steps, stop_early=False)
    singles = [
        rollout(ctl, Sphere(centre[b : b + 1], 0.04), robot.home(1), steps=steps, stop_early=False)
        for b in range(n)
    ]
    torch.testing.assert_close(
        batched.q, torch.cat([s.q for s in singles], dim=1), atol=1e-9, rtol=1e-7
    )
    for k in batched.costs:
        ref = torch.cat([s.costs[k] for s in singles], dim=1)
        torch.testing.assert_close(batched.costs[k], ref, atol=1e-9, rtol=1e-6)
    # The runs really differ from each other and really went somewhere.
    assert float((batched.q[-1] - batched.q[-1, :1]).abs().max()) > 0.05
    assert float((batched.q[-1] - batched.q[0]).abs().max()) > 0.3


def test_rollout_bad_input(robot):
    ctl = ReachGraspController(robot)
    shape = Sphere(torch.tensor([[0.5, 0.0, 0.04]], dtype=torch.float64), 0.04)
    with pytest.raises(InputDataError, match="steps"):
        rollout(ctl, shape, robot.home(1), steps=0)


def test_cli_reach(tmp_path):
    out = tmp_path / "reach"
    argv = ["reach", "--object", "cylinder", "--position", "0.55", "0.05", "0.06"]
    argv += ["--batch", "2", "--steps", "30", "--yaw", "0.2", "--out", str(out)]
    assert main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["object"] == "cylinder" and len(summary["robots"]) == 2
    keys = {"tip_distance", "opposition", "palm_alignment", "joint_limit_violations",
            "min_height_above_table", "steps", "converged"}  # fmt: skip
    for r in summary["robots"]:
        assert keys <= set(r)
        assert len(r["tip_distance"]) == 3
    assert summary["robots"][0]["object_position"] == [0.55, 0.05, 0.06]
    assert (out / "costs.png").stat().st_size > 1000
    assert (out / "posture.png").stat().st_size > 1000
    with pytest.raises(SystemExit):  # a usage error (tests/experiments/test_cli.py)
        main(["reach", "--object", "box", "--position", "0.5", "0", "0.05", "--size", "0.1",
              "--out", str(out)])  # fmt: skip
