"""Episodes on a chosen device: the setting is checked, and a device run matches the CPU's.

PyBullet stays on the CPU; ``EpisodeConfig.device`` moves every torch part of an episode (the
estimate and its touch updates, kinematics, controller, IK, sites). On the CPU an explicit
``device="cpu"`` is the default path, bit for bit; on CUDA (marked ``cuda``, skipped without a
GPU) a short batch of each shape source ends as on the CPU, to the round-off the chaotic
contact physics lets through.
"""

from __future__ import annotations

import dataclasses
import traceback

import numpy as np
import pytest
import torch
from torch.overrides import TorchFunctionMode

pytest.importorskip("pybullet")

from torch_gpis.errors import InputDataError  # noqa: E402
from torch_gpis.evaluation import EpisodeSpec  # noqa: E402
from torch_gpis.sim.batch import run_episode_records  # noqa: E402
from torch_gpis.sim.episode import EpisodeConfig, GraspEpisodes  # noqa: E402
from torch_gpis.sim.scene import ObjectSpec  # noqa: E402

# a short reach, lift and hold keep the runs quick
SHORT = {"hold_time": 0.2, "lift_time": 0.3, "lift_height": 0.02, "max_reach_ticks": 40,
         "max_close_ticks": 60}  # fmt: skip
PARAMETRIC = [ObjectSpec("ball", position=(0.55, 0.05)),
              ObjectSpec("box", position=(0.5, -0.1), yaw=0.4)]  # fmt: skip
CAMERA = [ObjectSpec("cylinder", position=(0.55, 0.05))]


@pytest.mark.parametrize("bad", ["gpu", "cuda:x", "meta", 3.5])
def test_a_bad_device_is_refused_naming_it(bad):
    with pytest.raises(InputDataError, match="`device`"):
        EpisodeConfig(device=bad)


def test_cuda_is_refused_without_cuda():
    if torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    with pytest.raises(InputDataError, match=r"`device` 'cuda' needs CUDA"):
        EpisodeConfig(device="cuda")
    with pytest.raises(InputDataError, match=r"`device` 'cuda' needs CUDA"):
        run_episode_records([EpisodeSpec("ball", (0.55, 0.0), 0.0, "parametric", 0).to_dict()],
                            device="cuda")  # fmt: skip


def test_the_device_is_written_out():
    assert EpisodeConfig().device == "cpu"
    assert EpisodeConfig(device=torch.device("cpu")).device == "cpu"


def _plain(outcomes) -> list[dict]:
    return [{k: v for k, v in dataclasses.asdict(o).items() if k != "wall_time"} for o in outcomes]


def test_an_explicit_cpu_device_is_the_default_path_bit_for_bit():
    default = GraspEpisodes(PARAMETRIC, EpisodeConfig(**SHORT)).run()
    run = GraspEpisodes(PARAMETRIC, EpisodeConfig(**SHORT, device="cpu"))
    explicit = run.run()
    assert _plain(explicit.outcomes) == _plain(default.outcomes)
    for key, v in default.trajectory.items():
        assert np.array_equal(explicit.trajectory[key], v, equal_nan=True), key
    assert run.q_cmd.device.type == "cpu" and run.potential.device.type == "cpu"
    spec = EpisodeSpec("ball", (0.55, 0.05), 0.0, "parametric", 3).to_dict()
    a, b = (run_episode_records([spec], config=SHORT, **kw) for kw in ({}, {"device": "cpu"}))
    assert [{k: v for k, v in r.items() if k != "wall_time"} for r in a] == [
        {k: v for k, v in r.items() if k != "wall_time"} for r in b
    ]


#: The modules of an episode's device path: every tensor they create names its device (the
#: device, or "cpu" where a value is host data by design: pad readings, grasp quality, records).
DEVICE_PATH = ("sim/episode.py", "sim/camera_gp.py", "sim/perception.py", "sim/standoff.py",
               "sim/row_potential.py", "sim/batch.py")  # fmt: skip
FACTORIES = {"zeros", "ones", "full", "empty", "tensor", "as_tensor", "eye", "arange", "linspace",
             "rand", "randn", "randint", "randperm", "scalar_tensor"}  # fmt: skip


class _Factories(TorchFunctionMode):
    """Where the device path calls a torch factory without a device (file:line)."""

    def __init__(self) -> None:
        super().__init__()
        self.sites: set[str] = set()

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if getattr(func, "__name__", "") in FACTORIES and kwargs.get("device") is None:
            frames = [f for f in traceback.extract_stack()[:-1] if "torch_gpis" in f.filename]
            where = frames[-1].filename.replace("\\", "/") if frames else ""
            if where.endswith(DEVICE_PATH):
                self.sites.add(f"{where.rsplit('torch_gpis/', 1)[-1]}:{frames[-1].lineno}")
        return func(*args, **kwargs)


def test_the_device_path_creates_every_tensor_on_a_named_device():
    # A CUDA run fails at the first CPU tensor that meets a device one; this finds the tensors
    # such a run would trip over without a GPU: short parametric, camera+touch (with its
    # records) and camera+explore episodes on an explicit device.
    runs = [("parametric", PARAMETRIC[:1], {}),
            ("camera+touch", CAMERA, {"gp_max_points": 40, "record_data": True}),
            ("camera+explore", CAMERA, {"gp_max_points": 40, "touches": 1, "explore_ticks": 30,
                                        "touch_policy": "random"})]  # fmt: skip
    with _Factories() as mode:
        for source, objects, more in runs:
            GraspEpisodes(objects, EpisodeConfig(**SHORT, **more, shape_source=source,
                                                 device="cpu")).run()  # fmt: skip
    assert not mode.sites, sorted(mode.sites)


def _agree(cuda, cpu) -> None:
    """Outcomes and trajectories of a CUDA run against the CPU's."""
    for o, r in zip(cuda.outcomes, cpu.outcomes, strict=True):
        assert (o.success, o.reason is None) == (r.success, r.reason is None), (o.reason, r.reason)
        assert o.touch_observations == pytest.approx(r.touch_observations, abs=2)
        for phase, n in r.ticks.items():
            assert o.ticks[phase] == pytest.approx(n, abs=3), phase
        if r.lift is not None:
            assert o.lift == pytest.approx(r.lift, abs=2e-3)
    # the reach before any contact is smooth: the joints follow the CPU's closely
    qc, qr = cuda.trajectory["q"], cpu.trajectory["q"]
    early = min(10, qc.shape[0], qr.shape[0])
    np.testing.assert_allclose(qc[:early], qr[:early], atol=1e-4)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize(
    ("source", "objects", "more"),
    [("parametric", PARAMETRIC, {}),
     ("camera+touch", CAMERA, {"gp_max_points": 60, "attempts": 2, "record_data": True})],
)  # fmt: skip
def test_episodes_on_cuda_end_as_on_the_cpu(source, objects, more):
    cfg = {**SHORT, **more, "shape_source": source}
    cpu = GraspEpisodes(objects, EpisodeConfig(**cfg)).run()
    run = GraspEpisodes(objects, EpisodeConfig(**cfg, device="cuda"))
    cuda = run.run()
    assert run.q_cmd.device.type == "cuda" and run.potential.device.type == "cuda"
    assert run.velocity.device.type == "cuda" and run.slopes.device.type == "cuda"
    _agree(cuda, cpu)
    if more.get("record_data"):  # the arrays come back to the host, as on the CPU
        for d, ref in zip(cuda.data, cpu.data, strict=True):
            assert set(d) == set(ref)
            assert all(isinstance(v, np.ndarray) for v in d.values())
            np.testing.assert_allclose(d["gp_center"], ref["gp_center"], atol=1e-6)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_the_batch_function_runs_on_cuda():
    specs = [EpisodeSpec("ball", (0.55, 0.05), 0.0, "parametric", 3).to_dict()]
    cpu = run_episode_records(specs, config=SHORT)
    cuda = run_episode_records(specs, config=SHORT, device="cuda")
    assert [r["success"] for r in cuda] == [r["success"] for r in cpu]
    assert cuda[0]["ticks"] == pytest.approx(cpu[0]["ticks"], abs=3)
