"""The viewpoint objective's image term: blurred and shift-averaged, so it moves less than the raw model under
shifts; unclipped, so images below the model's range still rank; a plug-in model works through the same contract."""

import cv2
import numpy as np
import pytest

from recommend_fixtures import HEIGHT, K, WIDTH, basis_poses, build_thirds_model, make_world
from server.pipeline.aesthetics import load_scorer
from server.pipeline.aesthetics.viewpoint import ViewpointConfig, ViewpointObjective


@pytest.fixture(scope="module")
def images():
    from server.pipeline.synthetic import basis_poses as demo_poses, default_K, make_world as demo_world

    world = demo_world(0)
    poses = demo_poses(world, 12)
    return [world.render(default_K(192, 144), p, 192, 144, supersample=2)[0] for p in poses]


def shifted(img, dx):
    return cv2.warpAffine(
        img,
        np.float32([[1, 0, dx], [0, 1, 0]]),
        (img.shape[1], img.shape[0]),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REFLECT,
    )


def test_the_image_term_moves_less_under_a_shift_than_the_raw_model(images):
    scorer = load_scorer()
    objective = ViewpointObjective(scorer.model)
    moved = [shifted(i, 1.0) for i in images]
    a, b = objective.image_scores(images), objective.image_scores(moved)
    raw_a, raw_b = scorer.model_scores(images), scorer.model_scores(moved)
    assert np.abs(a.mean - b.mean).mean() < 0.6 * np.abs(raw_a - raw_b).mean()
    assert np.all(a.spread >= 0) and a.mean.shape == (len(images),)
    again = objective.image_scores(images)
    np.testing.assert_array_equal(a.mean, again.mean)  # deterministic


def test_scores_below_the_model_range_are_not_clipped(tmp_path):
    # the thirds model outputs [0, 1]; declared range 0.9..1 puts two of the three below it: the photo score clips them
    # to 0, the viewpoint objective keeps their order
    model = build_thirds_model(tmp_path / "m.onnx", {"vantage.score_range": "0.9,1"})
    scorer = load_scorer(model)
    world = make_world()
    pose = basis_poses()[0].copy()
    imgs = []
    for x in (0.15, 0.3, 0.45):  # moving away from the optimum: lower and lower thirds scores
        pose[:, 3] = -np.array([x, -0.08, 0.0])
        imgs.append(world.render(K(), pose, WIDTH, HEIGHT)[0])
    raw = scorer.model.raw(imgs)[:, 0]
    assert raw[2] < raw[1] < 0.9 < raw[0]
    photo = [a.overall for a in scorer.score(imgs, attributes=False)]
    assert photo[1] == photo[2] == 0.0
    vp = ViewpointObjective(scorer.model, ViewpointConfig(blur_sigma=0.0, shift_grid=1)).image_scores(imgs).mean
    assert vp[1] < 0 and vp[2] < vp[1] < vp[0]
