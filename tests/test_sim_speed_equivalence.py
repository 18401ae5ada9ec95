"""The simulator's fast path against its reference (``reference=True``): the same recording.

The fast path here makes its frames in a child process (``simulate(process=True)``, the
default of a long scenario); ``test_sim_threads`` holds the thread and the serial loop to the
same bytes. The reference is the plain code the fast path replaced: every mesh into a new Open3D scene and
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
    # the fast path as it runs a long scenario: the frames in a process of their own
    return scenario, (simulate(scenario, fast, process=True), fast), (simulate(scenario, ref, reference=True), ref)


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


def test_noise_draws_in_their_own_arrays_are_numpys_own_stream():
    """NoiseDraws fills two sets of arrays in turn (uniform as a scaled random): frame after
    frame the numbers Generator.standard_normal / random / uniform(0.1, 0.9) / random give,
    the arrays of a frame untouched while the next one is drawn."""
    shape = (7, 9)
    for ahead in (True, False):
        draws = NoiseDraws(np.random.default_rng(3), shape, ahead=ahead)
        expected_rng = np.random.default_rng(3)
        for _ in range(4):
            got = draws.next(shape)
            copy = [a.copy() for a in got]
            expected = (expected_rng.standard_normal(shape), expected_rng.random(shape),
                        expected_rng.uniform(0.1, 0.9, shape), expected_rng.random(shape))
            for a, b in zip(got, expected):
                np.testing.assert_array_equal(a, b)
            if ahead:  # the next frame drawn meanwhile, into the other set: this one untouched
                draws._thread.join()
                for a, b in zip(got, copy):
                    np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="shape"):
        draws.next((3, 3))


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


def test_a_parts_bounds_hold_its_signed_distance_between_them(both):
    """GroundTruth's bounds of a part's signed distance (Open3D's, five-ray sign), outside,
    between and inside: its planes' (convex hull and box, ``_sim_kernels.probe_bounds``) never
    above; the exact distance to its triangles (``pair_distances``) Open3D's magnitude to
    1e-6 m (GroundTruth allows 1e-5); a brute-force check of the planes against qhull's."""
    from scipy.spatial import ConvexHull

    from mjca.selffilter import signed_distance
    from mjca.sim import _sim_kernels as K
    from mjca.sim.truth import GroundTruth

    loop = ClosedLoop(both[0])
    truth = GroundTruth(loop.robot, both[0].obstacles, loop.q0)
    part_scene_faces = [m.faces for ms in loop.robot.collision_meshes.values() for m in ms]
    raised = np.zeros(2, dtype=int)  # the box's planes over the sphere's, the hull's over the box's
    rng = np.random.default_rng(4)
    inside = 0
    rotation = np.ascontiguousarray(np.linalg.qr(rng.normal(size=(3, 3)))[0])  # a pose of the part
    translation = rng.normal(size=3)
    for k, part in enumerate(truth._parts):
        v = truth._part_vertices[k]
        lo, hi = v.min(axis=0), v.max(axis=0)
        c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
        p_link = c + rng.uniform(-1.5, 1.5, (400, 3)) * np.maximum(h, 0.01)
        p_base = np.ascontiguousarray(p_link @ rotation.T + translation)
        mesh = signed_distance(part.scene, p_link, nthreads=1, recheck_below=-1.0)  # every point's sign voted
        bounds = np.empty((1, len(p_base)))
        lo_k, hi_k = truth._plane_starts[k], truth._plane_starts[k + 1]
        args = (p_base, rotation[None], translation[None], (rotation @ part.center_link + translation)[None],
                np.array([part.radius]), np.array([-np.inf]), truth._plane_normals[lo_k:hi_k], truth._plane_offsets[lo_k:hi_k],
                np.array([0, hi_k - lo_k]), 0.0, 1e-6)
        K.probe_bounds(*args, 0.0, -1, bounds)
        sphere = bounds.copy()
        K.probe_bounds(*args, 0.5, 6, bounds)  # the box's planes, the pairs under 0.5 m
        box = bounds.copy()
        K.probe_bounds(*args, np.inf, 0, bounds)  # all the planes, every pair
        assert (sphere <= box).all() and (box <= bounds).all() and (bounds[0] <= mesh).all()
        raised += [int((box > sphere).sum()), int((bounds > box).sum())]
        assert (bounds[0] <= mesh).all()
        hull = ConvexHull(v).equations  # qhull's planes, brute force: the kernel's bound is theirs
        plane = (p_link @ hull[:, :3].T + hull[:, 3]).max(axis=1) - 1e-6
        np.testing.assert_allclose(np.maximum(bounds[0], plane), bounds[0], rtol=0, atol=1e-9)
        exact = np.empty(len(p_base))  # the exact distance to the triangles: Open3D's magnitude
        K.pair_distances(p_base, rotation[None], translation[None], np.ascontiguousarray(v[part_scene_faces[k]]),
                         np.array([0, len(part_scene_faces[k])]),
                         np.zeros(len(p_base), dtype=np.int64), np.arange(len(p_base)), exact)
        np.testing.assert_allclose(np.abs(mesh), exact, rtol=0, atol=1e-6)
        outside = bounds[0] > 0  # outside the hull: the signed distance is the distance
        np.testing.assert_allclose(mesh[outside], exact[outside], rtol=0, atol=1e-6)
        assert outside.sum() > 100
        inside += int((mesh < 0).sum())
        assert (bounds[0] > mesh - 0.01).mean() > 0.5  # tight: mostly within 1 cm of the truth
    assert inside > 100  # points inside the meshes were checked too
    assert (raised > 1000).all()


def test_ground_truth_step_after_step_near_a_board_is_the_references(both):
    """Consecutive control steps with a board sliding past the arm and a sphere beside it: each
    mesh clearance starts from the pair of the step before (``GroundTruth._argmin``), and is
    the reference's to 1e-9 m."""
    scenario = Scenario.from_dict({**BUSY, "obstacles": [
        {"shape": "box", "size": [0.4, 0.04, 0.4], "path": [[0.0, 0.1, -0.45, 0.6], [0.3, 0.1, -0.2, 0.6]]},
        {"shape": "sphere", "radius": 0.04, "path": [[0.0, 0.2, 0.3, 0.5], [0.3, 0.2, 0.12, 0.6]]}]})
    fast = ClosedLoop(scenario)
    ref = ClosedLoop(scenario, fast.robot, reference=True)
    checked = 0
    for i in range(0, 150, 15):
        t = i * fast.dt
        q = fast.q0 + 0.2 * np.sin(np.arange(7) + 4.0 * t)
        a, b = ref.truth(q, t), fast.truth(q, t)
        assert (a[2] is None) == (b[2] is None) and a[1] == b[1]
        if a[2] is not None:
            assert abs(a[2] - b[2]) <= 1e-9, (t, a[2], b[2])
            checked += 1
    assert checked > 6 and set(fast._truth._argmin) == {0, 1}


def test_the_frames_process_records_the_frames_threads_bytes(both, tmp_path):
    scenario, (_, fast), _ = both
    thread = tmp_path / "thread.mcap"
    simulate(scenario, thread, process=False)
    assert fast.read_bytes() == thread.read_bytes()
