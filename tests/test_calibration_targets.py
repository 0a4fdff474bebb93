import numpy as np
import pytest

from mocaplab.calibration import ACCEPTED, REASONS, SMALL, detect_targets
from mocaplab.errors import ShapeError


def test_detector_on_studio_images(small_dataset):
    imgs = small_dataset.load_frames(kind="calibration")
    bar = small_dataset.load_arrays("truth/bar")
    strays = bar["strays"]
    errs, false = [], 0
    rejected_strays = 0
    for p in range(imgs.shape[0]):
        for c in range(3):
            t = detect_targets(imgs[p, c])
            for q, why in zip(t.xy, t.reason, strict=True):
                d = np.linalg.norm(bar["projections"][c, p] - q, axis=1)
                k = int(np.argmin(d))
                if why == ACCEPTED:
                    near_stray = np.any((strays[:, 0] == c) & (strays[:, 1] == p) & (
                        np.hypot(strays[:, 2] - q[0], strays[:, 3] - q[1]) < 4))
                    if d[k] > 2 and not near_stray:
                        false += 1  # neither a target nor a (target-like) stray speck
                    elif bar["state"][c, p, k] == 0:
                        errs.append(d[k])
                elif d[k] > 5:
                    rejected_strays += 1
    assert 0.005 < np.median(errs) < 0.06
    assert false == 0
    assert rejected_strays > 5  # stray reflections were there, and refused


def test_a_blob_is_found_to_a_fraction_of_a_pixel_and_a_speck_is_too_small(rng):
    yy, xx = np.mgrid[:120, :160]
    centre = (70.3, 48.6)
    img = rng.normal(20, 1.5, (120, 160)) + 200 * np.exp(
        -((xx - centre[0]) ** 2 + (yy - centre[1]) ** 2) / (2 * 2.0**2))
    img[90, 30] = 220  # one hot pixel
    t = detect_targets(np.clip(img, 0, 255).astype(np.uint8))
    assert len(t.xy) == len(t.area) == len(t.reason) == 2
    assert 1e-4 < np.abs(t.accepted - centre).max() < 0.05  # the noise moved it, a little
    assert sorted(REASONS[r] for r in t.reason) == ["accepted", "too small"]
    assert set(t.reason) == {ACCEPTED, SMALL}


def test_a_plain_image_has_no_candidates():
    t = detect_targets(np.full((40, 60), 30, np.uint8))
    assert t.xy.shape == (0, 2) and t.accepted.shape == (0, 2)


def test_the_image_must_be_two_dimensional():
    with pytest.raises(ShapeError, match="image: expected shape"):
        detect_targets(np.zeros((40, 60, 3), np.uint8))
