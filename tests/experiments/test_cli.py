"""Every bad command-line value ends in one ``torch-gpis <command>: error:`` line and exit 2."""

import subprocess
import sys
from pathlib import Path

import pybullet_data
import pytest
import torch

from torch_gpis.cli import COMMANDS, build_parser, main
from torch_gpis.errors import InputDataError
from torch_gpis.sim.objects import resolve_objects

REACH = ["reach", "--object", "box", "--position", "0.55", "0", "0.05"]

BAD = [
    # (argv, option named in the message)
    (["grasp", "--position", "5", "5"], "--position X"),
    (["grasp", "--position", "0.55", "0.3"], "--position Y"),
    (["grasp", "--size", "-0.1", "0.05", "0.05"], "--size"),
    (["grasp", "--size", "0.1", "0.05"], "--size"),  # a box takes three
    (["grasp", "--object", "paper", "--size", "0.05"], "--size"),  # several objects
    (["grasp", "--mass", "-1"], "--mass"),
    (["grasp", "--mass", "inf"], "--mass"),
    (["grasp", "--friction", "-0.1"], "--friction"),
    (["grasp", "--object", "nosuch.urdf"], "--object"),
    (["grasp", "--object", "random_urdfs:005-002"], "--object"),
    (["grasp", "--pressure-threshold", "0"], "--pressure-threshold"),
    (["grasp", "--shape-source", "cmaera"], "--shape-source"),
    (["grasp", "--seed", "-3"], "--seed"),
    (["grasp", "--device", "cpux"], "--device"),
    (["reach", "--object", "box", "--position", "nan", "0", "0"], "--position"),
    (["reach", "--object", "box", "--position", "0.9", "0", "0.05"], "--position X"),
    (["reach", "--object", "box", "--position", "0.55", "0", "-0.1"], "--position Z"),
    ([*REACH, "--size", "0.1"], "--size"),
    ([*REACH, "--batch", "0"], "--batch"),
    ([*REACH, "--steps", "-1"], "--steps"),
    ([*REACH, "--spread", "-0.01"], "--spread"),
    ([*REACH, "--length-scale", "0"], "--length-scale"),
    ([*REACH, "--batch", "4", "--position", "0.41", "0", "0.05"], "--position X"),  # + spread
    ([*REACH, "--device", "cuda:99"], "--device"),
    (["evaluate", "--shape-source", "cmaera"], "--shape-source"),
    (["evaluate", "--objects", "box,nosuch.urdf"], "--objects"),
    (["evaluate", "--objects", ","], "--objects"),
    (["evaluate", "--placements", "0"], "--placements"),
    (["evaluate", "--seeds", "0"], "--seeds"),
    (["evaluate", "--workers", "0"], "--workers"),
    (["evaluate", "--batch", "-2"], "--batch"),
    (["evaluate", "--timeout", "0"], "--timeout"),
    (["evaluate", "--region", "0.6", "0.5", "-0.1", "0.1"], "--region"),
    (["evaluate", "--region", "0.45", "0.9", "-0.1", "0.1"], "--region X1"),
    (["evaluate", "--region", "0.45", "0.6", "nan", "0.1"], "--region"),
    (["evaluate", "--episode-fn", "torch_gpis.sim.batch:nosuch"], "--episode-fn"),
    (["evaluate", "--ray-address", "auto"], "--ray-address"),
    (["evaluate", "--touch-policy", "greedy"], "--touch-policy"),
    (["grasp", "--touch-policy", "best"], "--touch-policy"),
    (["estimate", "--objects", "0"], "--objects"),
    (["estimate", "--length-scale", "-1"], "--length-scale"),
    (["estimate", "--resolution", "1"], "--resolution"),
    (["estimate", "--source", "mesh", "--dim", "2"], "--dim"),
    (["estimate", "--source", "mesh", "--mesh", "nosuch"], "--mesh"),
    (["estimate", "--size", "0"], "--size"),
    (["demo", "--touches", "0"], "--touches"),
    (["demo", "--points", "-1"], "--points"),
    (["demo", "--device", "nosuchdevice"], "--device"),
]


@pytest.mark.parametrize(("argv", "option"), BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_value_is_a_usage_error(argv, option, tmp_path, capsys):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--out", str(out)])
    assert exc.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith(f"torch-gpis {argv[0]}: error: argument {option}")
    assert not out.exists()  # refused before any work (for evaluate: before any worker)


def test_console_script_prints_no_traceback(tmp_path):
    argv = ["grasp", "--object", "nosuch.urdf", "--out", str(tmp_path / "o")]
    r = subprocess.run(
        [sys.executable, "-m", "torch_gpis.cli", *argv], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert (
        r.stderr.strip().splitlines()[-1].startswith("torch-gpis grasp: error: argument --object")
    )


@pytest.mark.parametrize("argv", [REACH, ["grasp"], ["evaluate"], ["demo"]], ids=lambda a: a[0])
def test_cuda_device_refused_without_cuda(argv, tmp_path, capsys):
    if torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    with pytest.raises(SystemExit):
        main([*argv, "--device", "cuda", "--out", str(tmp_path)])
    err = capsys.readouterr().err.splitlines()[-1]
    assert "argument --device" in err and "CUDA is not available" in err


def test_episode_commands_refuse_a_device_they_cannot_run_on(capsys):
    # mps (where torch has it) or any type but cpu and cuda: the episodes run on neither
    from torch_gpis.experiments import grasp

    args = build_parser("grasp").parse_args(["grasp"])
    args.device = torch.device("meta")
    with pytest.raises(SystemExit):
        grasp.check_device(args._subparser, args)
    assert "argument --device: the episodes run on cpu or cuda, got meta" in capsys.readouterr().err


def test_evaluate_gives_its_workers_a_device_only_off_the_cpu():
    from torch_gpis.experiments.evaluate import _device

    assert _device(parse(["evaluate", "--out", "unused"])) is None
    args = parse(["evaluate", "--out", "unused"])
    args.device = torch.device("cuda:1")  # what --device cuda:1 gives where it exists
    assert _device(args) == "cuda:1"


def test_evaluate_refuses_a_device_its_batch_function_does_not_take(capsys):
    from torch_gpis.experiments import evaluate

    args = build_parser("evaluate").parse_args(
        ["evaluate", "--episode-fn", "tests.evaluation.synthetic:run_batch", "--out", "unused"]
    )
    args.device = torch.device("cuda")  # the check needs no GPU: validate reads the type only
    with pytest.raises(SystemExit):
        evaluate.validate(args._subparser, args)
    assert "argument --device: tests.evaluation.synthetic:run_batch takes no `device`" in (
        capsys.readouterr().err
    )


def test_evaluate_refuses_existing_results_without_resume(tmp_path, capsys):
    (tmp_path / "episodes.jsonl").write_text("")
    with pytest.raises(SystemExit):
        main(["evaluate", "--out", str(tmp_path)])
    assert "--resume" in capsys.readouterr().err.splitlines()[-1]


def parse(argv):
    parser = build_parser(argv[0])
    args = parser.parse_args(argv)
    sub = args._subparser
    del args._subparser
    __import__(COMMANDS[argv[0]][0], fromlist=["validate"]).validate(sub, args)
    return args


def test_every_command_takes_device():
    for name in COMMANDS:
        argv = REACH if name == "reach" else [name]
        args = parse([*argv, "--out", "unused", "--device", "cpu"])
        assert args.device == torch.device("cpu")


def test_grasp_and_evaluate_accept_the_same_names():
    names = "duck_vhacd.urdf,paper,random_urdfs:000-002"
    g = parse(["grasp", "--object", names])
    e = parse(["evaluate", "--objects", names])
    want = ["duck_vhacd.urdf", "box", "cylinder", "ball"]
    want += [f"random_urdfs/00{i}/00{i}.urdf" for i in range(3)]
    assert g.object == e.objects == want
    assert parse(["evaluate", "--objects", "duck_vhacd.urdf"]).objects == ["duck_vhacd.urdf"]
    assert parse(["evaluate"]).objects == ["box", "cylinder", "ball"]
    assert parse(["grasp"]).object == ["box"]


def test_touch_policy_reaches_the_episodes_only_when_given():
    from torch_gpis.experiments.grasp import episode_options

    for name in ("grasp", "evaluate"):
        args = parse([name, "--touch-policy", "random", "--touches", "3"])
        assert episode_options(args) == {"touches": 3, "touch_policy": "random"}
        assert "touch_policy" not in episode_options(parse([name]))  # the episode ids stay


def test_evaluate_accepts_shape_source_aliases():
    args = parse(
        ["evaluate", "--shape-source", "gp", "camera", "--region", "0.5", "0.6", "0", "0.1"]
    )
    assert args.shape_source == ["gp", "camera"] and args.region == [0.5, 0.6, 0.0, 0.1]


def test_resolve_objects_files_and_folders(tmp_path):
    (tmp_path / "b.urdf").write_text("<robot/>")
    (tmp_path / "a.obj").write_text("")
    (tmp_path / "notes.txt").write_text("")
    assert resolve_objects(str(tmp_path)) == [str(tmp_path / "b.urdf")]  # URDFs name their meshes
    (tmp_path / "b.urdf").unlink()
    assert resolve_objects(str(tmp_path)) == [str(tmp_path / "a.obj")]
    (tmp_path / "b.urdf").write_text("<robot/>")
    assert resolve_objects(f" box , {tmp_path / 'b.urdf'}") == ["box", str(tmp_path / "b.urdf")]
    # a pybullet_data folder keeps its names relative to pybullet_data
    sub = resolve_objects("random_urdfs/001")
    assert sub == ["random_urdfs/001/001.urdf"]
    assert (Path(pybullet_data.getDataPath()) / sub[0]).is_file()
    every = resolve_objects("random_urdfs")  # URDFs one level down
    assert len(every) >= 300 and every[:2] == [
        "random_urdfs/000/000.urdf",
        "random_urdfs/001/001.urdf",
    ]
    # a local numbered range, flat layout
    (tmp_path / "r").mkdir()
    for i in (7, 8):
        (tmp_path / "r" / f"{i:02d}.urdf").write_text("<robot/>")
    assert resolve_objects(f"{tmp_path / 'r'}:07-08") == [
        str(tmp_path / "r" / "07.urdf"),
        str(tmp_path / "r" / "08.urdf"),
    ]
    (tmp_path / "empty").mkdir()
    for bad in (str(tmp_path / "empty"), f"{tmp_path / 'r'}:07-09", str(tmp_path / "notes.txt")):
        with pytest.raises(InputDataError):
            resolve_objects(bad)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_commands_create_their_tensors_on_the_device(tmp_path):
    dev = ["--device", "cuda"]
    assert main([*REACH, "--steps", "5", "--out", str(tmp_path / "r"), *dev]) == 0
    est = ["estimate", "--objects", "4", "--max-observations", "3", "--resolution", "8"]
    assert main([*est, "--out", str(tmp_path / "e"), *dev]) == 0
    demo = ["demo", "--skip-grasp", "--touches", "8", "--resolution", "8"]
    assert main([*demo, "--out", str(tmp_path / "d"), *dev]) == 0


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_help_of_every_command(name, capsys):
    with pytest.raises(SystemExit) as exc:
        main([name, "--help"])
    assert exc.value.code == 0
    assert "--device" in capsys.readouterr().out


def test_late_input_error_is_a_usage_error(monkeypatch, tmp_path, capsys):
    # an input only the work itself can find wrong still ends in one error line, not a traceback
    import torch_gpis.experiments.reach as reach

    def run(args):
        raise InputDataError("`points` hold NaN")

    monkeypatch.setattr(reach, "run", run)
    with pytest.raises(SystemExit) as exc:
        main([*REACH, "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert capsys.readouterr().err.splitlines()[-1] == "torch-gpis reach: error: `points` hold NaN"


def test_grasp_site_option_passes_through_only_when_given():
    from torch_gpis.experiments.grasp import episode_options

    assert "grasp_site" not in episode_options(parse(["evaluate"]))  # the source's default
    assert episode_options(parse(["evaluate", "--grasp-site"]))["grasp_site"] is True
    assert episode_options(parse(["evaluate", "--no-grasp-site"]))["grasp_site"] is False
    assert episode_options(parse(["grasp", "--no-grasp-site"]))["grasp_site"] is False


def test_tip_variance_option_passes_through_only_when_given():
    from torch_gpis.experiments.grasp import episode_options
    from torch_gpis.sim.batch import _shared_settings

    assert "tip_variance" not in episode_options(parse(["evaluate"]))  # the config's default
    assert episode_options(parse(["evaluate", "--tip-variance"]))["tip_variance"] is True
    assert episode_options(parse(["grasp", "--no-tip-variance"]))["tip_variance"] is False
    # ... and reaches the episodes' config as a shared setting of the batch
    eps = [{"extra": {"tip_variance": True}}, {"extra": {"tip_variance": True}}]
    assert _shared_settings(eps) == {"tip_variance": True}


def test_evaluate_only_runs_a_part_with_the_whole_lists_placements(tmp_path, capsys):
    from torch_gpis.evaluation import load_episodes

    common = ["evaluate", "--episode-fn", "tests.evaluation.synthetic:run_batch",
              "--objects", "box,cylinder,ball", "--placements", "2", "--base-seed", "5",
              "--shape-source", "parametric", "--no-progress"]  # fmt: skip
    assert main([*common, "--out", str(tmp_path / "all")]) == 0
    assert main([*common, "--only", "cylinder,ball", "--out", str(tmp_path / "part")]) == 0
    whole = {r["episode_id"]: r for r in load_episodes(tmp_path / "all")}
    part = load_episodes(tmp_path / "part")
    assert sorted(r["object"] for r in part) == ["ball", "ball", "cylinder", "cylinder"]
    for r in part:  # the same episodes (ids, placements) as in the run of the whole list
        assert r["position"] == whole[r["episode_id"]]["position"]
    with pytest.raises(SystemExit):
        main([*common, "--only", "duck_vhacd.urdf", "--out", str(tmp_path / "none")])
    assert "argument --only" in capsys.readouterr().err
