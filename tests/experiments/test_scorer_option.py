"""``--scorer PATH`` of ``grasp`` and ``evaluate``: checked at parse time, passed by path."""

import pytest
import torch

from torch_gpis.cli import build_parser, main
from torch_gpis.control.grasp_scorer import GraspScorer, feature_names
from torch_gpis.errors import InputDataError
from torch_gpis.evaluation import make_specs
from torch_gpis.experiments.grasp import episode_options


@pytest.fixture
def checkpoint(tmp_path):
    torch.manual_seed(0)
    GraspScorer(feature_names(), hidden=4).eval().save(tmp_path / "s.pt")
    return tmp_path / "s.pt"


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["grasp", "--shape-source", "camera+touch", "--scorer", "NOSUCH"], "no checkpoint"),
        (["grasp", "--scorer", "CK"], "needs GP shape sources"),  # parametric by default
        (["evaluate", "--scorer", "CK"], "needs GP shape sources"),  # parametric among them
        (["evaluate", "--shape-source", "gp", "--scorer", "JUNK"], "not a checkpoint"),
        (["evaluate", "--shape-source", "gp", "--scorer-rejections", "1"], "needs --scorer"),
        (["evaluate", "--shape-source", "gp", "--scorer", "CK", "--scorer-rejections", "-1"], "-1"),
    ],
)
def test_bad_scorer_is_a_usage_error(argv, message, checkpoint, tmp_path, capsys):
    (tmp_path / "junk.pt").write_bytes(b"junk")
    argv = [{"CK": str(checkpoint), "JUNK": str(tmp_path / "junk.pt")}.get(a, a) for a in argv]
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--out", str(tmp_path / "out")])
    assert exc.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith(f"torch-gpis {argv[0]}: error: argument --scorer") and message in last
    assert not (tmp_path / "out").exists()


def test_evaluate_passes_the_absolute_path_to_the_episodes(checkpoint, monkeypatch):
    from torch_gpis.sim.batch import _shared_settings
    from torch_gpis.sim.episode import EpisodeConfig

    monkeypatch.chdir(checkpoint.parent)
    argv = ["evaluate", "--shape-source", "camera+touch", "--scorer", "s.pt"]
    args = build_parser("evaluate").parse_args(argv)
    assert episode_options(args) == {"scorer": str(checkpoint.resolve())}
    specs = make_specs(["box"], 2, ["camera+touch"], 1, ((0.45, 0.65), (-0.1, 0.1)),
                       extra=episode_options(args))  # fmt: skip
    eps = [s.to_dict() for s in specs]
    settings = _shared_settings(eps)
    assert settings == {"scorer": str(checkpoint.resolve())}
    assert EpisodeConfig(shape_source="camera+touch", **settings).scorer == settings["scorer"]
    with pytest.raises(InputDataError, match="GP shape source"):
        EpisodeConfig(shape_source="parametric", **settings)
    with pytest.raises(InputDataError, match="no checkpoint"):
        EpisodeConfig(shape_source="camera", scorer="nosuch.pt")
    eps[1]["extra"] = {}
    with pytest.raises(InputDataError, match="scorer"):
        _shared_settings(eps)


def test_scorer_rejections_reach_the_episodes(checkpoint):
    from torch_gpis.sim.batch import _shared_settings
    from torch_gpis.sim.episode import EpisodeConfig

    argv = ["evaluate", "--shape-source", "camera+touch", "--scorer", str(checkpoint),
            "--scorer-rejections", "2"]  # fmt: skip
    args = build_parser("evaluate").parse_args(argv)
    options = episode_options(args)
    assert options["scorer_rejections"] == 2
    specs = make_specs(["box"], 1, ["camera+touch"], 1, ((0.45, 0.65), (-0.1, 0.1)),
                       extra=options)  # fmt: skip
    settings = _shared_settings([s.to_dict() for s in specs])
    assert EpisodeConfig(shape_source="camera+touch", **settings).scorer_rejections == 2
    with pytest.raises(InputDataError, match="scorer_rejections"):
        EpisodeConfig(shape_source="camera+touch", scorer_rejections=-1)
