"""The landmark engine on real photos shipped in dependencies."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from facemorph.landmarks import FaceTracker, track_landmarks
from facemorph.landmarks.detector import box_iou, ssd_anchors, weighted_nms
from facemorph.sources import Frame

from .conftest import inter_ocular

#: The issue's bound for transformed photos: 2% of the inter-ocular distance.
TRANSFORM_TOL_IOD = 0.02


@pytest.mark.parametrize("photo", ["astronaut", "grace_hopper"])
def test_one_face_anatomically_sane(request, fresh, photo):
    image = request.getfixturevalue(photo)
    result = fresh(image)
    assert result.found and result.presence > 0.9
    assert len(fresh.detect(image)) == 1
    lm = result.landmarks
    assert lm.shape == (478, 3) and lm.dtype == np.float32
    assert np.isfinite(lm).all() and 0 <= result.tongue_out < 0.5
    eyes_y = (lm[33, 1] + lm[263, 1]) / 2
    assert eyes_y < lm[1, 1] < lm[13, 1]  # eyes above the nose tip, nose above the mouth (y down)
    assert lm[263, 0] > lm[33, 0]  # the subject's left eye at larger image x
    assert np.all((lm[:, 0] > 0) & (lm[:, 0] < image.shape[1]) & (lm[:, 1] > 0) & (lm[:, 1] < image.shape[0]))


def _warp(image, angle_deg, scale):
    """Rotate about the centre, then resample the whole image by ``scale`` (the face keeps its share
    of the frame, as when the same scene is filmed at another resolution)."""
    h, w = image.shape[:2]
    nw, nh = round(w * scale), round(h * scale)
    # cv2 pixel centres at integers; ours at +0.5: conjugate by the half-pixel shift
    m = cv2.getRotationMatrix2D((w / 2 - 0.5, h / 2 - 0.5), angle_deg, 1.0)
    m[:, :] *= np.array([[nw / w], [nh / h]])
    m[0, 2] += 0.5 * (nw / w) - 0.5
    m[1, 2] += 0.5 * (nh / h) - 0.5
    out = cv2.warpAffine(image, m, (nw, nh), flags=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT)
    shift = np.array([0.5, 0.5])
    full = np.vstack([m, [0, 0, 1]])
    full[:2, 2] += full[:2, :2] @ -shift + shift
    return out, full


@pytest.mark.parametrize(("angle", "scale"), [(30, 1.0), (-30, 1.0), (15, 0.5), (0, 0.5), (-20, 0.75)])
def test_rotated_and_scaled_photo_gives_same_landmarks(fresh, astronaut, angle, scale):
    ref = fresh(astronaut).landmarks
    fresh.reset()
    warped, m = _warp(astronaut, angle, scale)
    got = fresh(warped)
    assert got.found
    back = np.linalg.solve(m, np.vstack([got.landmarks[:, :2].T, np.ones(478)]))[:2].T
    err = np.linalg.norm(back - ref[:, :2], axis=1).mean()
    assert err < TRANSFORM_TOL_IOD * inter_ocular(ref)


@pytest.mark.parametrize("code", [cv2.ROTATE_90_CLOCKWISE, cv2.ROTATE_180, cv2.ROTATE_90_COUNTERCLOCKWISE])
def test_orientation_search_finds_turned_faces(astronaut, code):
    upright = FaceTracker()(astronaut).landmarks
    turned = cv2.rotate(astronaut, code)
    auto = FaceTracker(orientation="auto")
    result = auto(turned)
    assert result.found
    # map back: undo the rotation on the landmarks
    h, w = astronaut.shape[:2]
    x, y = result.landmarks[:, 0], result.landmarks[:, 1]
    back = {cv2.ROTATE_90_CLOCKWISE: (y, h - x), cv2.ROTATE_180: (w - x, h - y),
            cv2.ROTATE_90_COUNTERCLOCKWISE: (w - y, x)}[code]
    err = np.linalg.norm(np.stack(back, axis=1) - upright[:, :2], axis=1).mean()
    assert err < TRANSFORM_TOL_IOD * inter_ocular(upright)


def test_non_faces_give_no_face(fresh):
    import skimage.data

    crops = skimage.data.lfw_subset()[100:]  # the last 100 are non-face background crops
    rng = np.random.default_rng(0)
    frames = [np.repeat((c * 255).astype(np.uint8)[..., None], 3, axis=2) for c in crops]
    frames += [np.zeros((480, 640, 3), np.uint8), np.full((480, 640, 3), 255, np.uint8),
               rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), np.zeros((1, 1, 3), np.uint8)]
    for image in frames:
        fresh.reset()
        r = fresh(image)
        assert not r.found
        assert np.isnan(r.landmarks).all() and r.presence == 0.0


def test_faces_in_lfw_crops_are_found(fresh):
    import skimage.data

    crops = skimage.data.lfw_subset()[:100]
    found = 0
    for c in crops:
        fresh.reset()
        found += fresh(np.repeat((c * 255).astype(np.uint8)[..., None], 3, axis=2)).found
    assert found >= 90  # tiny 25 px crops; the detector's range is for faces this small


def test_moving_photo_is_tracked_without_redetection(astronaut):
    frames = []
    h, w = astronaut.shape[:2]
    canvas = np.zeros((640, 800, 3), np.uint8)
    for i in range(40):
        dx, dy = int(140 + 3 * i), int(40 + 1.5 * i)
        img = canvas.copy()
        img[dy : dy + h, dx : dx + w] = astronaut
        frames.append(Frame(img, i / 30, i))
    track = track_landmarks(frames, FaceTracker(), decode_thread=False)
    assert track.found.all()
    assert track.detected.tolist() == [True] + [False] * 39
    # the track follows the motion: the nose tip advances by 3 px per frame, with sub-pixel jitter
    x = track.landmarks[:, 1, 0]
    slope, offset = np.polyfit(np.arange(40), x, 1)
    assert slope == pytest.approx(3.0, abs=0.1)
    assert np.abs(x - (slope * np.arange(40) + offset)).max() < 1.5


def test_track_lost_and_redetected(astronaut):
    black = np.zeros_like(astronaut)
    frames = [Frame(x, i / 30, i) for i, x in enumerate([astronaut, astronaut, black, black, astronaut])]
    track = track_landmarks(frames, FaceTracker(), decode_thread=False)
    assert track.found.tolist() == [True, True, False, False, True]
    assert track.detected.tolist() == [True, False, True, True, True]
    assert np.isnan(track.landmarks[2:4]).all()


def test_two_faces_keep_identity(astronaut, grace_hopper):
    import cv2 as _cv2

    def face_crop(image):
        d = FaceTracker().detect(image)[0]
        x0, y0 = (d.center - d.size).astype(int).clip(0)
        x1, y1 = (d.center + d.size).astype(int)
        return _cv2.resize(image[y0:y1, x0:x1], (200, 200))

    canvas = np.zeros((240, 480, 3), np.uint8)
    canvas[20:220, 10:210] = face_crop(astronaut)
    canvas[20:220, 270:470] = face_crop(grace_hopper)
    tracker = FaceTracker(max_faces=2)
    faces = tracker.process_all(canvas)
    assert all(f.found for f in faces)
    xs = sorted(float(f.landmarks[1, 0]) for f in faces)
    assert xs[0] < 210 < 270 < xs[1]
    first = [float(f.landmarks[1, 0]) for f in faces]
    again = [float(f.landmarks[1, 0]) for f in tracker.process_all(canvas)]
    assert np.allclose(first, again, atol=2.0)  # each slot keeps its face


def test_anchor_count_and_layout():
    a = ssd_anchors()
    assert a.shape == (896, 2)
    assert np.allclose(a[0], [0.5 / 16, 0.5 / 16]) and np.allclose(a[512], [0.5 / 8, 0.5 / 8])


def test_weighted_nms_merges_overlaps():
    values = np.zeros((3, 16))
    values[:, :4] = [[0.5, 0.5, 0.2, 0.2], [0.52, 0.5, 0.2, 0.2], [0.1, 0.1, 0.1, 0.1]]
    out = weighted_nms(values, np.array([0.9, 0.6, 0.8]))
    assert len(out) == 2
    merged, score = out[0]
    assert score == pytest.approx(0.9)
    assert merged[0] == pytest.approx((0.5 * 0.9 + 0.52 * 0.6) / 1.5)


def test_box_iou_analytic():
    a = np.array([[0.0, 0, 2, 2]])
    b = np.array([[1.0, 1, 3, 3], [5.0, 5, 6, 6]])
    assert np.allclose(box_iou(a, b), [[1 / 7, 0.0]])


def test_tracker_validates_arguments(tracker):
    with pytest.raises(ValueError, match="max_faces"):
        FaceTracker(max_faces=0)
    with pytest.raises(ValueError, match="orientation"):
        FaceTracker(orientation="sideways")
    with pytest.raises(ValueError, match=r"image: expected \(h, w, 3\) uint8"):
        tracker(np.zeros((10, 10), np.uint8))
