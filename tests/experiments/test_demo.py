import json

import torch

from torch_gpis.cli import main


def test_demo_shape_part_end_to_end(tmp_path):
    rc = main(
        ["demo", "--skip-grasp", "--out", str(tmp_path), "--touches", "30", "--resolution", "24"]
    )
    assert rc == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    objects = summary["shape_estimation"]["objects"]
    assert set(objects) == {"box", "can", "ball"}
    # the ball is a sphere: touches with normals recover it almost exactly
    assert objects["ball"]["shaped prior mean"]["iou"] > 0.9
    assert (tmp_path / "shapes" / "shapes.png").stat().st_size > 10_000
    assert (tmp_path / "shapes" / "estimate_ball.ply").exists()


def test_cli_help_lists_every_command(capsys):
    from torch_gpis.cli import COMMANDS

    assert main([]) == 2
    text = capsys.readouterr().out
    for name in COMMANDS:
        assert name in text


def test_demo_grasp_part_passes_the_device_on(tmp_path, monkeypatch):
    from torch_gpis.experiments import demo, grasp

    seen = []

    def run(args):  # the grasp command, without its episodes
        seen.append((args.shape_source, args.device))
        args.out.mkdir(parents=True)
        (args.out / "summary.json").write_text(json.dumps({"success": True}))
        return 0

    monkeypatch.setattr(grasp, "run", run)
    out = demo.grasp_part(tmp_path, seed=0, device="cpu")
    assert sorted(out) == ["camera+touch", "parametric"]
    assert seen == [("parametric", torch.device("cpu")), ("camera+touch", torch.device("cpu"))]
