"""`vantage mpi` and `vantage render` end to end on a tiny scene, and their errors for bad input."""

import json

import cv2
import numpy as np

from server.cli import main
from server.pipeline.image_metrics import psnr
from tests.mpi_scenes import H, K, W, plane_scene, translation_pose


def test_mpi_and_render_commands(tmp_path, capsys):
    scene, world = plane_scene(tmp_path / "scene")
    assert main(["mpi", str(tmp_path / "scene"), "--planes", "9"]) == 0
    assert "9 planes" in capsys.readouterr().out
    assert main(["mpi", str(tmp_path / "scene"), "--planes", "9"]) == 0
    assert "cached" in capsys.readouterr().out
    pose = translation_pose(0.05, 0.02, 0.05)
    (tmp_path / "pose.json").write_text(
        json.dumps({"K": K.tolist(), "width": W, "height": H, "cam_from_world": pose.tolist()})
    )
    out = tmp_path / "out.png"
    assert (
        main(
            [
                "render",
                str(tmp_path / "scene"),
                "--pose",
                str(tmp_path / "pose.json"),
                "-o",
                str(out),
                "--planes",
                "9",
                "--coverage",
                str(tmp_path / "cov.png"),
            ]
        )
        == 0
    )
    image = cv2.cvtColor(cv2.imread(str(out)), cv2.COLOR_BGR2RGB)
    truth, _ = world.render(K, pose, W, H)
    assert psnr(image, truth) > 35
    assert cv2.imread(str(tmp_path / "cov.png"), cv2.IMREAD_GRAYSCALE).min() > 250


def test_bad_inputs_are_one_line_errors(tmp_path, capsys):
    scene, _ = plane_scene(tmp_path / "scene")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"K": K.tolist(), "width": W, "height": H}))
    assert main(["render", str(tmp_path / "scene"), "--pose", str(bad), "-o", str(tmp_path / "o.png")]) == 2
    err = capsys.readouterr().err
    assert "cam_from_world" in err and "Traceback" not in err
    bad.write_text(json.dumps({"K": K.tolist(), "width": W, "height": H, "cam_from_world": np.eye(3).tolist()}))
    assert main(["render", str(tmp_path / "scene"), "--pose", str(bad), "-o", str(tmp_path / "o.png")]) == 2
    assert main(["mpi", str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err
