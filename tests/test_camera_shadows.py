"""UAV shadows are drawn on their bounding boxes only: the image must equal shading the
whole frame (the first implementation), bit for bit, shadows at the image's edges included."""

import cv2
import numpy as np

from sitl.camera import _UAV_SHADOW_RADIUS_M, CameraModel, CameraPose, _ground_texture, pixel_to_world, render_camera


def _whole_frame(cam, pose, uav_ne_m, seed):
    s = cam.supersample
    v, u = np.mgrid[0:cam.height_px * s, 0:cam.width_px * s].astype(np.float64)
    ne = pixel_to_world(cam, pose, np.stack(((u + 0.5) / s, (v + 0.5) / s), axis=-1))
    img = _ground_texture(ne, seed)
    for p in uav_ne_m:
        dn, de = ne[..., 0] - p[0], ne[..., 1] - p[1]
        arm = (np.abs(np.abs(dn) - np.abs(de)) < 0.05) & (np.hypot(dn, de) < _UAV_SHADOW_RADIUS_M)
        img = np.where(arm[..., None], img * 0.3, img)
    img = cv2.resize(img.astype(np.float32), (cam.width_px, cam.height_px), interpolation=cv2.INTER_AREA)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def test_shadows_on_their_boxes_equal_shading_the_whole_frame():
    cam, rng = CameraModel(), np.random.default_rng(11)
    shaded = 0
    for i in range(30):
        pose = CameraPose(*rng.uniform(-5, 5, 2), -rng.uniform(2.0, 8.0), rng.uniform(-3, 3))
        half = cam.metres_per_pixel(pose.height_m) * cam.width_px / 2
        # shadows inside the view, across its edges and outside it
        uav = np.array([pose.north_m, pose.east_m])[None] + rng.uniform(-1.3, 1.3, (6, 2)) * half
        got = render_camera(cam, pose, np.zeros((0, 2)), np.zeros(0), uav_ne_m=uav, texture_seed=i)
        assert np.array_equal(got, _whole_frame(cam, pose, uav, i))
        shaded += not np.array_equal(got, render_camera(cam, pose, np.zeros((0, 2)), np.zeros(0), texture_seed=i))
    assert shaded >= 20, "too few views had a shadow in them: the test would prove little"
