import numpy as np
import pytest

from shapegen_data import camera
from shapegen_data.config import CameraConfig, PoseConfig


def test_intrinsics_match_lens_and_sensor():
    K = camera.intrinsics(CameraConfig())
    assert K[0, 0] == pytest.approx(50 / 32 * 256) and K[1, 1] == K[0, 0]
    # The principal point is the image centre: the centre of pixel (127, 127) is (127.5, 127.5).
    assert K[0, 2] == 128.0 and K[1, 2] == 128.0


def test_look_at_conventions():
    cam = CameraConfig()
    m = camera.look_at(0.0, 0.0, cam.distance)
    # Azimuth 0, elevation 0: camera on +z, looking at the origin, +y up (image y down).
    assert np.allclose(camera.transform(m, np.zeros((1, 3))), [[0, 0, 2.75]])
    assert np.allclose(m[:3, :3] @ [0, 1, 0], [0, -1, 0])
    assert np.allclose(m[:3, :3] @ [1, 0, 0], [1, 0, 0])  # +x is image right
    # Elevation raises the camera toward +y; azimuth turns it about +y.
    up = np.linalg.inv(camera.look_at(0.0, 30.0, 2.2))[:3, 3]
    assert up[1] > 0 and np.linalg.norm(up) == pytest.approx(2.2)
    turned = np.linalg.inv(camera.look_at(90.0, 0.0, 2.2))[:3, 3]
    assert np.allclose(turned, [2.2, 0, 0])
    # The camera's up vector is the projection of +y: image "up" has no sideways tilt.
    for az, el in [(37.0, 20.0), (200.0, -45.0)]:
        r = camera.look_at(az, el, 2.2)[:3, :3]
        y_img = r @ [0, 1, 0]
        assert abs(y_img[0]) < 1e-12 and y_img[1] < 0
        assert np.allclose(r @ r.T, np.eye(3)) and np.linalg.det(r) == pytest.approx(1.0)


def test_sample_views_ranges_distance_and_determinism():
    cam, poses = CameraConfig(), PoseConfig(dof=2, views=25)
    v = camera.sample_views(0, "uid_a", poses, cam)
    assert v.world_to_camera.shape == (25, 4, 4)
    assert (v.azimuth >= 0).all() and (v.azimuth < 360).all()
    assert (v.elevation >= -50).all() and (v.elevation <= 50).all()
    centres = np.linalg.inv(v.world_to_camera)[:, :3, 3]
    assert np.allclose(np.linalg.norm(centres, axis=1), 2.75)
    assert np.allclose(v.object_rotation, np.eye(3))
    again = camera.sample_views(0, "uid_a", poses, cam)
    assert np.array_equal(v.world_to_camera, again.world_to_camera)
    other = camera.sample_views(0, "uid_b", poses, cam)
    assert not np.allclose(v.azimuth, other.azimuth)


def test_three_dof_rotation_is_applied_and_uniform():
    cam = CameraConfig()
    v3 = camera.sample_views(0, "u", PoseConfig(dof=3, views=3), cam)
    r = v3.object_rotation
    assert np.allclose(r @ r.T, np.eye(3)) and np.linalg.det(r) == pytest.approx(1.0)
    assert not np.allclose(r, np.eye(3))
    view = camera.look_at(v3.azimuth[0], v3.elevation[0], cam.distance)
    assert np.allclose(v3.world_to_camera[0][:3, :3], view[:3, :3] @ r)
    # Uniform over SO(3): the image of +y covers the whole sphere (both hemispheres, tilt).
    ys = np.array([camera.object_rotation(0, f"o{i}", PoseConfig()) @ [0, 1, 0]
                   for i in range(400)])
    assert ys[:, 1].min() < -0.9 and ys[:, 1].max() > 0.9
    assert abs(ys.mean(axis=0)).max() < 0.15


def test_project_back_project_round_trip():
    cam = CameraConfig(resolution=64)
    K = camera.intrinsics(cam)
    w2c = camera.look_at(33.0, 12.0, cam.distance)
    depth = np.zeros((64, 64))
    depth[10:20, 30:40] = 2.0
    pts = camera.back_project(depth, K, w2c)
    proj = camera.project(pts, K, w2c)
    r, c = np.nonzero(depth)
    assert np.allclose(proj[:, 0], c + 0.5) and np.allclose(proj[:, 1], r + 0.5)
    assert np.allclose(proj[:, 2], 2.0)


def test_blender_camera_and_the_originals_frame():
    w2c = camera.look_at(45.0, 10.0, 2.2)
    bl = camera.blender_camera_matrix(w2c)
    # Blender's camera looks along its local -z: that axis points at the origin.
    fwd = -bl[:3, 2]
    assert np.allclose(fwd, -bl[:3, 3] / np.linalg.norm(bl[:3, 3]))
    # The original's frame: camera at (0, 0, 2.2) looking down -z, +y up; scaled to 2.75.
    m = camera.original_to_camera(2.2, 2.75)
    assert np.allclose(camera.transform(m, np.array([[0, 0, 2.2]])), 0)        # the camera
    assert np.allclose(camera.transform(m, np.zeros((1, 3))), [[0, 0, 2.75]])  # the object
    assert np.allclose(camera.transform(m, np.array([[0, 1.0, 2.2]]))[0], [0, -1.25, 0])  # up
    assert np.allclose(camera.transform(m, np.array([[1.0, 0, 2.2]]))[0], [1.25, 0, 0])  # right
    # A lamp faces along the camera's view (+z in the camera frame: its local -z).
    lamp = camera.lamp_matrix_world(w2c, np.array([0.0, 0.0, -1.0]))
    facing = (w2c[:3, :3] @ -lamp[:3, 2])
    assert np.allclose(facing, [0, 0, 1])
    assert np.allclose(camera.transform(w2c, lamp[None, :3, 3]), [[0, 0, -1.0]])
