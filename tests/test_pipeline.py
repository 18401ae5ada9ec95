import numpy as np
import pytest

import mjca
from mjca.sim.demo import demo_frame


@pytest.fixture(scope="module")
def frame(panda):
    return demo_frame(panda, gap=0.12)


def test_demo_frame_distance_matches_ground_truth(panda, frame):
    result = mjca.Pipeline(panda, frame.intrinsics, frame.T_base_camera).process(frame.depth, frame.q, 1.5)
    # the camera sees the sphere's near side; voxel centroids sit inside the surface by < 1 cm
    assert result.distance.distance == pytest.approx(frame.true_distance, abs=0.01)
    # every obstacle point is on the sphere: the robot and the floor are gone
    radial = np.linalg.norm(result.obstacles - frame.obstacle_center, axis=1)
    assert len(result.obstacles) > 10 and radial.max() < frame.obstacle_radius + 0.01
    counts = [result.counts[s] for s in mjca.pipeline.STAGES]
    assert counts == sorted(counts, reverse=True)
    assert result.counts["robot_removed"] > 100
    assert result.stamp == 1.5 and set(result.timings) >= {"voxel", "self_filter", "forces", "total"}
    # the sphere is within rho of the wrist segment only: forces at its two joints, none elsewhere
    magnitudes = np.linalg.norm(result.forces.forces, axis=1)
    assert magnitudes[-1] > 0 and magnitudes[-2] > 0 and magnitudes[0] == 0
    expected = mjca.joint_forces(result.obstacles, result.skeleton, panda.radii)
    np.testing.assert_allclose(result.forces.forces, expected.forces)


def test_robot_alone_gives_no_obstacles(panda):
    from mjca.sim.render import DepthRenderer, robot_meshes_base

    intr = mjca.CameraIntrinsics.kinect_v2()
    T = mjca.look_at((1.8, 0.3, 0.9), (0.4, 0.0, 0.4))
    q = panda.home
    depth = DepthRenderer(intr).render(robot_meshes_base(panda, q), T)
    result = mjca.Pipeline(panda, intr, T).process(depth, q)
    assert result.counts["outliers"] > 100 and result.counts["self_filter"] == 0
    assert result.distance.distance == np.inf
    assert not result.forces.forces.any()


def test_params_toml_round_trip(tmp_path):
    params = mjca.PipelineParams(voxel_size=0.03, outlier_two_sided=True, crop_lower=(-1, -1, 0.0))
    path = tmp_path / "p.toml"
    path.write_text(params.to_toml())
    assert mjca.PipelineParams.from_toml(path) == params
    path.write_text("[pipeline]\nrho = 0.25\nvoxel_sise = 0.02\n")
    with pytest.raises(ValueError, match="voxel_sise"):
        mjca.PipelineParams.from_toml(path)
    with pytest.raises(ValueError, match="rho"):
        mjca.PipelineParams(rho=0.0)
    with pytest.raises(ValueError, match="force_mode"):
        mjca.PipelineParams(force_mode="sum")


def test_bad_frames(panda, frame):
    pipeline = mjca.Pipeline(panda, frame.intrinsics, frame.T_base_camera)
    with pytest.raises(ValueError, match="shape"):
        pipeline.process(frame.depth[:-1], frame.q)
    with pytest.raises(ValueError, match="q must have"):
        pipeline.process(frame.depth, frame.q[:-1])
    with pytest.raises(ValueError, match="T_base_camera"):
        mjca.Pipeline(panda, frame.intrinsics, np.eye(3))


def test_a_blind_camera_is_no_sensor_data_for_the_controller(panda, frame):
    """An all-zero frame, or float depth in mm (every pixel past the range), is not 'all clear':
    the controller does not take it, the frame held before it ages, and the watchdog stops."""
    pipeline = mjca.Pipeline(panda, frame.intrinsics, frame.T_base_camera)
    depth_m = np.asarray(frame.depth, dtype=np.float32) / (1000.0 if frame.depth.dtype == np.uint16 else 1.0)
    blind = {
        "zeros": np.zeros_like(frame.depth),
        "float mm": depth_m * 1000.0,
    }
    for name, depth in blind.items():
        result = pipeline.process(depth, frame.q, 0.05)
        assert result.counts["valid"] == 0 and result.distance.distance == np.inf, name
        controller = mjca.Controller(panda, mjca.HoldTask.from_configuration(panda, frame.q))
        controller.update(result)
        command = controller.step(0.05, frame.q)
        assert command.state == "stopped" and "no valid frame yet" in command.reason, name
        assert "1 frame(s) so far had no valid depth pixel" in command.reason
        seen = pipeline.process(frame.depth, frame.q, 0.1)
        assert seen.counts["valid"] > 0 and seen.distance.distance < 0.3
        controller.update(seen)
        assert controller.step(0.1, frame.q).state != "stopped"
        timeout = controller.params.watchdog_timeout
        t = 0.1
        while t < 0.1 + timeout - 0.01:  # blind frames at 30 Hz: the sphere seen at 0.1 s is held
            t += 1 / 30
            controller.update(pipeline.process(depth, frame.q, t))
            command = controller.step(t, frame.q)
            assert command.state != "stopped" and command.min_distance == pytest.approx(seen.distance.distance)
        t += 1 / 30
        controller.update(pipeline.process(depth, frame.q, t))
        command = controller.step(t, frame.q)
        assert command.state == "stopped" and np.array_equal(command.qd, np.zeros(panda.nq))
        assert "frame is" in command.reason and "frame(s) since had no valid depth pixel" in command.reason
