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


def test_the_image_term_does_not_see_what_a_renderer_filled_along_the_border(images):
    # a candidate may have up to 3 % of its pixels unseen by every MPI, a band along its border that the renderer
    # fills; whatever the fill, the image term is the same, and a change inside the frame still moves it
    objective = ViewpointObjective(load_scorer().model)
    h, w = images[0].shape[:2]
    band = int(0.03 * w)  # 5 px of 192: within the 3 % left out
    smeared, striped, inner = [], [], []
    for img in images[:4]:
        a = img.copy()
        a[:, w - band :] = img[:, w - band - 1 : w - band].mean(0)  # a push-pull-like smear of the last seen column
        smeared.append(a)
        b = img.copy()
        b[:, :band] = 255 * (np.arange(h)[:, None, None] % 2)  # stripes
        striped.append(b)
        c = img.copy()
        c[h // 3 : h // 2, w // 3 : w // 2] = 0  # a dark patch well inside the frame
        inner.append(c)
    base = objective.image_scores(images[:4]).mean
    np.testing.assert_allclose(objective.image_scores(smeared).mean, base, atol=1e-6)
    np.testing.assert_allclose(objective.image_scores(striped).mean, base, atol=1e-6)
    assert np.abs(objective.image_scores(inner).mean - base).min() > 1e-3
    # without the crop the smeared border does change the score
    bare = ViewpointObjective(load_scorer().model, ViewpointConfig(border_band=0.0))
    assert np.abs(bare.image_scores(smeared).mean - bare.image_scores(images[:4]).mean).max() > 1e-4
