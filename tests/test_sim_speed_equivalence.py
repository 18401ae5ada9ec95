"""The simulator's fast path against its reference (``reference=True``): the same recording.

The reference is the plain code the fast path replaced: every mesh into a new Open3D scene and
every ray cast per frame (``DepthRenderer.render``), the noise model in numpy
(``KinectV2Noise.apply``), the clearances obstacle by obstacle in Python
(``envelope_clearance``, ``mesh_clearance``). Held to it: the depth images to the millimetre
(identical uint16), the clearances to 1e-9 m, the joint states and the noise generator's stream.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from mjca.evaluate import read_json_topic
from mjca.sim.loop import ClosedLoop, simulate
from mjca.sim.noise import KinectV2Noise, NoiseDraws, to_millimetres
from mjca.sim.render import DepthRenderer, MeshGroup, SceneRenderer, posed_vertices, robot_meshes_base
from mjca.sim.scenario import Scenario

# a sphere and a capsule within reach of the arm, a room (walls), Kinect noise three times worse
BUSY = {
    "name": "busy",
    "duration": 0.3,
    "seed": 3,
    "robot": {"config": "panda", "q0": [0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785]},
    "camera": {"position": [1.8, 0.0, 0.9], "look_at": [0.4, 0.0, 0.4], "noise": "kinect_v2", "noise_scale": 3.0},
    "scene": {"floor": True, "walls": True},
    # the paper's law: proxsuite's QP (the default escape) is not reproducible to the last bit
    # from run to run, and the joint states are compared exactly here
    "control": {"avoidance": "forces"},
    "task": {"type": "hold"},
    "obstacles": [
        {"shape": "sphere", "radius": 0.05, "path": [[0.0, 0.46, 0.45, 0.45], [0.5, 0.46, 0.16, 0.45]]},
        {"shape": "capsule", "radius": 0.04, "length": 0.3, "axis": [0.0, 1.0, 1.0],
         "path": [[0.0, 0.45, 0.0, 0.95], [0.5, 0.45, 0.0, 0.75]]},
    ],
}
BOX = {"shape": "box", "size": [0.3, 0.04, 0.3], "path": [[0.0, 0.3, -0.45, 0.5], [0.5, 0.3, -0.3, 0.5]]}


def _depths(path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        out = {}
        for _, channel, message, decoded in reader.iter_decoded_messages(
                topics=["/kinect2/sd/image_depth", "/joint_states"]):
            out.setdefault(channel.topic, []).append((message.log_time, decoded))
    return out


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    folder = tmp_path_factory.mktemp("speed")
    scenario = Scenario.from_dict(BUSY)
    fast, ref = folder / "fast.mcap", folder / "reference.mcap"
    return scenario, (simulate(scenario, fast), fast), (simulate(scenario, ref, reference=True), ref)


def test_fast_simulation_records_what_the_reference_records(both):
    _, (s_fast, fast), (s_ref, ref) = both
    assert (s_fast.frames, s_fast.steps) == (s_ref.frames, s_ref.steps) == (10, 151)
    a, b = _depths(fast), _depths(ref)
    assert len(a["/kinect2/sd/image_depth"]) == len(b["/kinect2/sd/image_depth"]) == 10
    for (ta, x), (tb, y) in zip(a["/kinect2/sd/image_depth"], b["/kinect2/sd/image_depth"]):
        assert ta == tb
        x, y = np.frombuffer(bytes(x.data), "<u2"), np.frombuffer(bytes(y.data), "<u2")
        assert (y > 0).sum() > 100_000  # a real image, noise and drop-outs in it
        np.testing.assert_array_equal(x, y)  # to the millimetre
    # the arm went the same way (so the pipeline and controller saw the same frames)
    for (_, x), (_, y) in zip(a["/joint_states"], b["/joint_states"]):
        assert list(x.position) == list(y.position)
    _, ca = read_json_topic(fast, "/sim/clearance")
    _, cb = read_json_topic(ref, "/sim/clearance")
    assert len(ca) == len(cb) == 151
    checked = 0
    for x, y in zip(ca, cb):
        assert (x["nearest_obstacle"], x["collision"], x["state"]) == (y["nearest_obstacle"], y["collision"], y["state"])
        for key in ("clearance_m", "mesh_clearance_m", "static_clearance_m", "ee_error_m"):
            assert (x[key] is None) == (y[key] is None), key
            if x[key] is not None:
                assert abs(x[key] - y[key]) <= 1e-9, (key, x[key], y[key])
        # the arm's closing speed: finite differences (1e-4 s) of clearances equal to 1e-12 m
        assert abs(x["closing_speed_mps"] - y["closing_speed_mps"]) <= 1e-6
        checked += x["mesh_clearance_m"] is not None
        assert x["end_effector"] == pytest.approx(y["end_effector"], abs=1e-12)
    assert checked > 30  # the meshes were checked on many steps (obstacles within 0.25 m)
    assert abs(s_fast.min_clearance_m - s_ref.min_clearance_m) <= 1e-9
    assert s_fast.collision == s_ref.collision and s_fast.avoid_entries == s_ref.avoid_entries
    # the pipeline's own outputs too
    _, da = read_json_topic(fast, "/mjca/distance")
    _, db = read_json_topic(ref, "/mjca/distance")
    assert json.dumps(da) == json.dumps(db)


def _with_box(scenario: Scenario) -> Scenario:
    return Scenario.from_dict({**BUSY, "obstacles": BUSY["obstacles"] + [BOX]})


def test_scene_renderer_gives_the_reference_image(both):
    scenario = _with_box(both[0])
    loop = ClosedLoop(scenario)
    ref = DepthRenderer(loop.intrinsics)
    rng = np.random.default_rng(5)
    renderer = SceneRenderer(loop.intrinsics, loop.T_base_camera, loop.static_meshes, static_index=1)
    links = list(loop.robot.collision_meshes)
    parts = [(link, part) for link in links for part in loop.robot.collision_meshes[link]]
    for k in range(4):
        q = np.clip(loop.q0 + rng.normal(0.0, 0.3, 7), loop.robot.lower, loop.robot.upper)
        t = rng.uniform(0.0, scenario.duration)
        meshes = robot_meshes_base(loop.robot, q) + loop.static_meshes + [o.mesh(t) for o in scenario.obstacles]
        depth, cosine = ref.render(meshes, loop.T_base_camera, with_incidence=True)
        poses = loop.robot.link_poses(q, links)
        groups = [MeshGroup([posed_vertices(p.vertices, poses[link]) for link, p in parts], [p.faces for _, p in parts])]
        groups += [MeshGroup([o.mesh(t).vertices], [o.mesh(t).faces]) for o in scenario.obstacles]
        fast_depth, fast_cosine = renderer.render(groups)
        np.testing.assert_array_equal(fast_depth, depth)
        np.testing.assert_array_equal(fast_cosine, cosine)
        # the posed vertices are trimesh's own
        np.testing.assert_array_equal(np.vstack(groups[0].vertices), np.vstack([m.vertices for m in meshes[:len(parts)]]))
    # fewer rays than the image's were cast: the rest hit the floor and walls only
    assert renderer.rays_cast < 4 * loop.intrinsics.width * loop.intrinsics.height / 2


def test_fused_noise_gives_the_reference_image_from_the_same_draws(both):
    scenario = both[0]
    loop = ClosedLoop(scenario)
    depth, cosine = loop.renderer.render(
        robot_meshes_base(loop.robot, loop.q0) + loop.static_meshes + [o.mesh(0.2) for o in scenario.obstacles],
        loop.T_base_camera, with_incidence=True)
    for scale in (1.0, 3.0):
        noise = KinectV2Noise.heavy(scale)
        a, b, c = (np.random.default_rng(11) for _ in range(3))
        ahead = NoiseDraws(c, depth.shape)
        for _ in range(3):  # frame after frame: the stream stays in step
            expected = to_millimetres(noise.apply(depth, cosine, a))
            np.testing.assert_array_equal(noise.noisy_millimetres(depth, cosine, b), expected)
            np.testing.assert_array_equal(noise.noisy_millimetres(depth, cosine, ahead), expected)
            assert 0 < (expected == 0).sum() < expected.size  # drop-outs and misses, not all
        # drawing in place leaves the generator where apply leaves it
        assert a.bit_generator.state == b.bit_generator.state
    with pytest.raises(ValueError, match="alike"):
        noise.noisy_millimetres(depth, cosine[:10], np.random.default_rng(0))


def test_ground_truth_matches_the_reference_on_every_shape(both):
    scenario = _with_box(both[0])
    fast = ClosedLoop(scenario)
    ref = ClosedLoop(scenario, fast.robot, reference=True)
    rng = np.random.default_rng(2)
    meshes = 0
    for _ in range(25):
        q = np.clip(fast.q0 + rng.normal(0.0, 0.25, 7), fast.robot.lower, fast.robot.upper)
        t = rng.uniform(-0.1, scenario.duration + 0.1)
        a, b = ref.truth(q, t), fast.truth(q, t)
        assert a[1] == b[1]
        assert abs(a[0] - b[0]) <= 1e-9 and abs(a[3] - b[3]) <= 1e-9
        assert (a[2] is None) == (b[2] is None)
        if a[2] is not None:
            meshes += 1
            assert abs(a[2] - b[2]) <= 1e-9
        np.testing.assert_array_equal(a[4], b[4])
    assert meshes > 5


def test_closing_speed_from_the_steps_kinematics_is_the_references(both):
    """GroundTruth.closing_speed takes c(q) from the clearance call at the very (q, t) before
    it: the same number as computing it afresh, and the reference's to 1e-6 m/s (differences of
    clearances equal to 1e-12 m over delta 1e-4)."""
    scenario = _with_box(both[0])
    fast = ClosedLoop(scenario)
    ref = ClosedLoop(scenario, fast.robot, reference=True)
    alone = ClosedLoop(scenario, fast.robot)  # no clearance call before its closing_speed
    rng = np.random.default_rng(7)
    for _ in range(12):
        q = np.clip(fast.q0 + rng.normal(0.0, 0.25, 7), fast.robot.lower, fast.robot.upper)
        qd = rng.normal(0.0, 0.5, 7)
        t = rng.uniform(0.0, scenario.duration)
        nearest = fast.truth(q, t)[1]
        got = fast.closing_speed(q, qd, t, nearest)
        assert got == alone.closing_speed(q, qd, t, nearest)
        assert abs(got - ref.closing_speed(q, qd, t, nearest)) <= 1e-6
        # another q than the last clearance call's: computed afresh, not taken from it
        other = np.clip(q + 0.05, fast.robot.lower, fast.robot.upper)
        assert fast.closing_speed(other, qd, t, nearest) == alone.closing_speed(other, qd, t, nearest)


def test_an_obstacle_that_stayed_is_rendered_from_its_kept_arrays(both):
    """The posed vertices of an obstacle that did not move are the same read-only array frame
    after frame, and SceneRenderer keeps its pixel box and tensor: the images are those of
    fresh arrays, and a moved obstacle (a new array) is seen where it went."""
    scenario = both[0]
    loop = ClosedLoop(scenario)
    kept = loop._mesh_groups(loop.q0, 0.5)
    again = loop._mesh_groups(loop.q0, 0.6)  # the sphere's path ends at 0.5 s: it stays
    assert again[1].vertices[0] is kept[1].vertices[0] and not kept[1].vertices[0].flags.writeable
    fresh = [MeshGroup([np.array(v) for v in g.vertices], g.faces) for g in again]
    renderer = SceneRenderer(loop.intrinsics, loop.T_base_camera, loop.static_meshes, static_index=1)
    first = renderer.render(kept)
    second = renderer.render(again)
    other = SceneRenderer(loop.intrinsics, loop.T_base_camera, loop.static_meshes, static_index=1)
    for a, b in zip(second, other.render(fresh)):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(first, second):
        np.testing.assert_array_equal(a, b)
    moved = loop._mesh_groups(loop.q0, 0.1)
    assert moved[1].vertices[0] is not kept[1].vertices[0]
    for a, b in zip(renderer.render(moved), other.render([MeshGroup([np.array(v) for v in g.vertices], g.faces)
                                                          for g in moved])):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(renderer.render(moved)[0], first[0])


def test_a_parts_box_bounds_its_signed_distance_from_below(both):
    """GroundTruth's box bound: the signed distance to a part's axis-aligned box (link frame)
    is never above the mesh's own (Open3D's, five-ray sign), outside, between and inside."""
    from mjca.selffilter import signed_distance
    from mjca.sim.truth import GroundTruth

    loop = ClosedLoop(both[0])
    truth = GroundTruth(loop.robot, both[0].obstacles, loop.q0)
    rng = np.random.default_rng(4)
    inside = 0
    for k, part in enumerate(truth._parts):
        c, h = truth._part_box_centers[k], truth._part_box_halves[k]
        p = c + rng.uniform(-1.5, 1.5, (400, 3)) * h
        q = np.abs(p - c) - h
        box = np.sqrt((np.maximum(q, 0.0) ** 2).sum(axis=1)) + np.minimum(q.max(axis=1), 0.0)
        mesh = signed_distance(part.scene, p, nthreads=1, recheck_below=-1.0)  # every point's sign voted
        assert (box - 1e-6 <= mesh).all()
        inside += int((mesh < 0).sum())
    assert inside > 100  # points inside the meshes were checked too
