"""The closed loop: a rendered Kinect session driving the same Pipeline and Controller a real
robot would use, recorded like a real capture, with the ground truth beside it.

Timing: control at ``control_rate`` (500 Hz), camera at ``camera.rate`` (30 Hz). A frame is
taken at the control tick nearest to each camera time; its result reaches the controller
``camera.delay`` s later (default one camera period: acquisition plus processing). The arm is
a velocity-controlled robot whose joint velocity follows the command with a first-order lag
of time constant ``velocity_lag`` (20 ms), integrated at the control rate and held inside its
position limits. Everything random (noise) comes from one generator seeded by the scenario.

The recording holds:
- the inputs in ROS 2 conventions, as kinect2_bridge and a robot driver record them:
  ``/kinect2/sd/image_depth`` (``sensor_msgs/msg/Image``, 16UC1 mm), ``/kinect2/sd/camera_info``,
  ``/joint_states`` at every control tick, ``/tf_static`` (base to camera);
- the pipeline's and controller's outputs (``/mjca/...``, see ``mjca.io.output``);
- the ground truth: ``/sim/obstacles`` (``foxglove.SceneUpdate``, at the camera rate) and
  ``/sim/clearance`` (JSON, every control step).
The loop perceives exactly the uint16 frame it records, at the joint state it records, so
``mjca filter`` on the recording reproduces the loop's forces. A frame's ``/mjca/distance``
state is the state of the first control step that uses the frame (the step at its arrival,
``camera.delay`` after it was taken), as in ``mjca filter``.

Speed (``simulate``'s ``overlap``, the default): a frame reaches the controller ``camera.delay``
after it is taken, so its rendering, noise, image encoding and pipeline run in a process of
their own (``mjca.sim._frames.ProcessFrames``: its own ``ClosedLoop`` of the scenario, no GIL
shared) while the main thread runs the control steps and the ground truth up to its arrival;
where no child process may be started, in a thread (``ThreadFrames``, with a ``Robot`` twin:
Pinocchio's data are per thread). The frames are made one after another in
the order taken (the noise generator's stream stays in step), the depth image is handed to
the writer before it is made (its message keeps its place in the file), and the writer
compresses its chunks in a third thread (``mjca.io._writer_thread``): the recording is byte
for byte the serial loop's.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import trimesh

from ..control import ControlParams, Controller, HoldTask, PolygonTask
from ..errors import InputError
from ..io.schemas import CLEARANCE_SCHEMA, SIM_TOPICS
from ..params import dataclass_from_table
from ..pipeline import Pipeline
from ..robot import Robot
from ..transforms import look_at
from ._frames import PROCESS_MIN_DURATION_S  # noqa: F401 -- its home before ``frames_process``
from ._frames import CAMERA_FRAME, ProcessFrames, ThreadFrames, frames_process
from .noise import KinectV2Noise, NoiseDraws, NoiseTerms, to_millimetres
from .render import DepthRenderer, MeshGroup, SceneRenderer, posed_vertices, robot_meshes_base
from .scenario import ObstacleSpec, Scenario
from .truth import GroundTruth, envelope_clearance, mesh_clearance, payload_clearance

__all__ = ["SimulationSummary", "ClosedLoop", "simulate", "CLEARANCE_SCHEMA", "SIM_TOPICS"]

#: The recording's clock at scenario time 0, s: ROS treats a zero stamp as unset.
SIM_EPOCH = 1.0

# Mesh clearance is computed where the capsules are this close (m); farther, no contact.
_MESH_CHECK_DISTANCE = 0.25
#: The recording's chunk compression: LZ4 takes about 2.4x less CPU than zstd for a file
#: about 1.6x larger (benchmarks/RESULTS.md, session 8); a simulation is a scratch artefact.
RECORDING_COMPRESSION = "lz4"
# The thread switch interval while the frames' thread runs, s (see _switch_interval).
_OVERLAP_SWITCH_INTERVAL = 0.0005


@dataclass(frozen=True)
class SimulationSummary:
    """What a finished (or interrupted) simulation wrote."""

    path: Path
    frames: int
    steps: int
    complete: bool
    min_clearance_m: float
    collision: bool
    avoid_entries: int


def _robot_twin(robot: Robot) -> Robot:
    """The robot with Pinocchio data of its own (the same model, meshes and cache), for a
    second thread: Pinocchio's ``Data`` holds each kinematics call's results."""
    robot.collision_meshes  # noqa: B018 -- loaded once, shared (read only)
    twin = copy.copy(robot)
    twin._data = robot.model.createData()
    return twin


def _static_meshes(scenario: Scenario) -> list[trimesh.Trimesh]:
    meshes = []
    if scenario.floor:
        floor = trimesh.creation.box(extents=(8.0, 8.0, 0.02))
        floor.apply_translation((0.0, 0.0, -0.01))
        meshes.append(floor)
    if scenario.walls:
        for extents, center in (((0.05, 6.0, 3.0), (-1.6, 0.0, 1.5)),
                                ((6.0, 0.05, 3.0), (0.0, 2.2, 1.5)),
                                ((6.0, 0.05, 3.0), (0.0, -2.2, 1.5))):
            wall = trimesh.creation.box(extents=extents)
            wall.apply_translation(center)
            meshes.append(wall)
    return meshes


class ClosedLoop:
    """One scenario's simulated robot, camera and controller, stepped at the control rate.

    Args:
        scenario: the parsed ``Scenario``.
        robot: optional pre-loaded robot (must be the scenario's).
        reference: render, add noise and compute the ground truth the plain way (every mesh
            into a new scene and every ray cast per frame, the noise model in numpy, the
            clearances obstacle by obstacle in Python): the definition the fast path (the
            default: ``SceneRenderer``, ``KinectV2Noise.noisy_millimetres``, ``GroundTruth``)
            is held to. Both give the same depth images and clearances.
        oracle: perceive the obstacles' true surfaces (``mjca.sim.oracle``: every side, no
            occlusion, noise or self-filter) instead of the rendered image; ``simulate`` then
            hands each frame to the controller at once. The image is still rendered and
            recorded. The pipeline's occlusion, reach (``fill_margin``) and held points are
            off: nothing is hidden.
        frames_only: only what ``render`` and ``pipeline`` need (no controller, task or
            ground truth): the frames process's loop (``mjca.sim._frames.ProcessFrames``).
        pipeline_threads: the pipeline's threads a frame (``Pipeline``'s ``threads``; None:
            its default). The same results whatever the count.
    """

    def __init__(self, scenario: Scenario, robot: Robot | None = None, *, reference: bool = False,
                 oracle: bool = False, frames_only: bool = False, pipeline_threads: int | None = None):
        self.scenario = scenario
        self.reference = bool(reference)
        self.oracle = None
        self.robot = robot or scenario.load_robot()  # with the scenario's payloads
        robot = self.robot
        source = scenario.source or scenario.name
        try:
            self.q0 = robot.home if scenario.q0 is None else robot.check_q(scenario.q0, "robot.q0")
            self.T_base_camera = look_at(scenario.camera.position, scenario.camera.look_at)
        except ValueError as exc:  # the scenario's q0 or camera
            raise InputError(f"{source}: {exc}") from None
        self.intrinsics = scenario.camera.intrinsics
        self.pipeline_params = scenario.pipeline
        #: what ``render`` and ``pipeline`` use: a twin of ``robot`` on the fast path, so that
        #: a frame can be made in a thread beside the control steps (``simulate``'s overlap)
        self.frame_robot = robot if self.reference else _robot_twin(robot)
        pipeline_params = scenario.pipeline
        if oracle:
            from .oracle import OracleSurfaces

            self.oracle = OracleSurfaces(scenario.obstacles)
            pipeline_params = dataclasses.replace(pipeline_params, occlusion="none", fill_margin=0.0,
                                                  hold_vanished=False)
        self.pipeline = Pipeline(self.frame_robot, self.intrinsics, self.T_base_camera, pipeline_params,
                                 threads=pipeline_threads)
        self.renderer = DepthRenderer(self.intrinsics)
        self.noise = KinectV2Noise.heavy(scenario.camera.noise_scale) if scenario.camera.noise == "kinect_v2" else None
        self.rng = np.random.default_rng(scenario.seed)
        self.static_meshes = _static_meshes(scenario)
        if not self.reference:
            self._scene = SceneRenderer(self.intrinsics, self.T_base_camera, self.static_meshes, static_index=1)
            self._links = list(robot.collision_meshes)
            parts = [(link, part) for link in self._links for part in robot.collision_meshes[link]]
            self._part_links = [link for link, _ in parts]
            self._part_vertices = [np.asarray(part.vertices, dtype=np.float64) for _, part in parts]
            self._part_faces = [np.asarray(part.faces) for _, part in parts]
            self._surfaces = [o.surface() for o in scenario.obstacles]
            self._posed_obstacles: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # i: (centre, vertices)
            self._draws = None  # the noise's draws, made a frame ahead from the first frame on
            self._terms = None if self.noise is None else NoiseTerms(self.noise, *self._scene.static_images)
        if frames_only:
            return
        where = f"{source}: [control]"
        control = dict(scenario.control)
        control.setdefault("control_rate", scenario.control_rate)
        control.setdefault("rho", scenario.pipeline.rho)
        self.control_params = dataclass_from_table(ControlParams, control, where)
        if scenario.task.type == "hold":
            self.task = HoldTask(robot.end_effector(self.q0))
        else:
            t = scenario.task
            self.task = PolygonTask(t.center, t.radius, t.sides, t.normal, t.period)
        self.controller = Controller(robot, self.task, self.control_params, voxel_size=scenario.pipeline.voxel_size)
        self.skeleton0 = robot.skeleton_points(self.q0)
        self.dt = 1.0 / self.control_rate
        if not self.reference:
            self._truth = GroundTruth(robot, scenario.obstacles, self.q0, _MESH_CHECK_DISTANCE)

    @property
    def control_rate(self) -> float:
        return self.control_params.control_rate

    def render(self, q: np.ndarray, t: float) -> np.ndarray:
        """(H, W) uint16 mm depth of the scene at (q, t), noise applied."""
        if not self.reference:
            return self.noisy(*self.exact_images(q, t))
        meshes = robot_meshes_base(self.robot, q) + self.static_meshes
        meshes += [o.mesh(t) for o in self.scenario.obstacles]
        depth, cosine = self.renderer.render(meshes, self.T_base_camera, with_incidence=True)
        if self.noise is not None:
            depth = self.noise.apply(depth, cosine, self.rng)
        return to_millimetres(depth)

    def exact_images(self, q: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The fast path's (H, W) float32 exact z-depth (m) and |cos| of incidence at (q, t)
        (``render`` before the noise)."""
        return self._scene.render(self._mesh_groups(q, t))

    def noisy(self, depth: np.ndarray, cosine: np.ndarray) -> np.ndarray:
        """The fast path's (H, W) uint16 mm of ``exact_images``' images: the noise applied
        (the generator's next frame of draws), rounded."""
        if self.noise is None:
            return to_millimetres(depth)
        if self._draws is None:
            self._draws = NoiseDraws(self.rng, depth.shape)
        terms = self._terms.of(depth, cosine, self._scene.cast)
        return self.noise.noisy_millimetres(depth, cosine, self._draws, terms)

    def _mesh_groups(self, q: np.ndarray, t: float) -> list[MeshGroup]:
        """The robot and each obstacle as the meshes ``render``'s reference poses, base frame."""
        poses = self.frame_robot.link_poses(q, self._links)
        groups = [MeshGroup([posed_vertices(v, poses[link]) for v, link in zip(self._part_vertices, self._part_links)],
                            self._part_faces)]
        for i, (obstacle, surface) in enumerate(zip(self.scenario.obstacles, self._surfaces)):
            center = obstacle.center(t)
            known = self._posed_obstacles.get(i)
            if known is None or not np.array_equal(known[0], center):
                shift = np.eye(4)  # ObstacleSpec.mesh: apply_translation's matrix
                shift[:3, 3] = center
                vertices = posed_vertices(surface.vertices, shift)
                if vertices is surface.vertices or vertices.base is not None:  # the shortcut: the mesh's own
                    vertices = vertices.copy()
                vertices.flags.writeable = False  # the same array while the obstacle stays (SceneRenderer's cache)
                known = self._posed_obstacles[i] = (center, vertices)
            groups.append(MeshGroup([known[1]], [surface.faces]))
        return groups

    def truth(self, q: np.ndarray, t: float) -> tuple[float, int, float | None, float, np.ndarray]:
        """``clearance(q, t)`` and the (3,) end-effector point at q, base frame, m."""
        if not self.reference:
            best, nearest, mesh, static, skeleton = self._truth.clearance(q, t)
            return best, nearest, mesh, static, skeleton[-1]
        return (*self.clearance(q, t), self.robot.end_effector(q))

    def closing_speed(self, q: np.ndarray, qd: np.ndarray, t: float, nearest: int, delta: float = 1e-4) -> float:
        """The speed at which the arm's own motion qd (rad/s) closes the envelope clearance to
        obstacle ``nearest`` at (q, t), m/s (positive: the closest robot point moves toward it;
        the obstacle held where it is at t): -(c(q + qd delta) - c(q)) / delta. 0 without one."""
        if nearest < 0:
            return 0.0
        if not self.reference:
            return self._truth.closing_speed(q, qd, t, nearest, delta)
        robot = self.robot
        ahead = np.clip(q + qd * delta, robot.lower, robot.upper)
        obstacle = self.scenario.obstacles[nearest]
        now = envelope_clearance(obstacle, t, robot.skeleton_points(q), robot.radii)[0]
        later = envelope_clearance(obstacle, t, robot.skeleton_points(ahead), robot.radii)[0]
        return -(later - now) / delta

    def clearance(self, q: np.ndarray, t: float) -> tuple[float, int, float | None, float]:
        """(clearance, nearest obstacle, mesh clearance or None, static clearance) at (q, t), m."""
        if not self.reference:
            return self._truth.clearance(q, t)[:4]
        skeleton = self.robot.skeleton_points(q)
        payloads, payloads0 = self.robot.posed_payloads(q), self.robot.posed_payloads(self.q0)

        def envelope(o, skeleton, payloads):  # the capsules' and the payloads' surfaces (SPEC 10.3)
            return min(envelope_clearance(o, t, skeleton, self.robot.radii)[0], payload_clearance(o, t, payloads))

        best, nearest, static = math.inf, -1, math.inf
        for i, obstacle in enumerate(self.scenario.obstacles):
            c = envelope(obstacle, skeleton, payloads)
            if c < best:
                best, nearest = c, i
            static = min(static, envelope(obstacle, self.skeleton0, payloads0))
        mesh = None
        if nearest >= 0 and best < _MESH_CHECK_DISTANCE:
            mesh = min(
                mesh_clearance(o, t, self.robot, q)
                for o in self.scenario.obstacles
                if envelope(o, skeleton, payloads) < _MESH_CHECK_DISTANCE
            )
        return best, nearest, mesh, static


def _obstacle_scene(obstacles: tuple[ObstacleSpec, ...], t: float, stamp: float, frame_id: str):
    """``foxglove.SceneUpdate`` of the obstacles' shapes at scenario time t, stamped ``stamp``."""
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from scipy.spatial.transform import Rotation

    update = SceneUpdate()
    sec, nsec = divmod(int(round(stamp * 1e9)), 1_000_000_000)
    for i, obstacle in enumerate(obstacles):
        entity = update.entities.add()
        entity.timestamp.seconds, entity.timestamp.nanos = sec, nsec
        entity.frame_id = frame_id
        entity.id = obstacle.name or f"obstacle_{i}"
        c = obstacle.center(t)

        def pose(p, position, orientation=(0.0, 0.0, 0.0, 1.0)):
            p.position.x, p.position.y, p.position.z = (float(v) for v in position)
            p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = (float(v) for v in orientation)

        color = (0.9, 0.4, 0.1, 0.6)
        if obstacle.shape == "box":
            cube = entity.cubes.add()
            pose(cube.pose, c)
            cube.size.x, cube.size.y, cube.size.z = (float(v) for v in obstacle.size)
            cube.color.r, cube.color.g, cube.color.b, cube.color.a = color
            continue
        ends = [c] if obstacle.shape == "sphere" else list(obstacle.segment(t))
        for end in ends:
            sphere = entity.spheres.add()
            pose(sphere.pose, end)
            sphere.size.x = sphere.size.y = sphere.size.z = 2.0 * obstacle.radius
            sphere.color.r, sphere.color.g, sphere.color.b, sphere.color.a = color
        if obstacle.shape == "capsule":
            cylinder = entity.cylinders.add()
            rotation, _ = Rotation.align_vectors([obstacle.axis], [[0.0, 0.0, 1.0]])
            pose(cylinder.pose, c, rotation.as_quat())
            cylinder.size.x = cylinder.size.y = 2.0 * obstacle.radius
            cylinder.size.z = obstacle.length
            cylinder.bottom_scale = cylinder.top_scale = 1.0
            cylinder.color.r, cylinder.color.g, cylinder.color.b, cylinder.color.a = color
    return update


@contextlib.contextmanager
def _switch_interval(seconds: float | None):
    """The interpreter's thread switch interval set to ``seconds`` (None: unchanged) for the
    block, restored after. With the frames' thread, the main thread gives up the GIL in every
    compiled or numpy call of a control step and then waits for it up to this interval (5 ms
    by default): a shorter one keeps the control steps going."""
    import sys

    if seconds is None:
        yield
        return
    before = sys.getswitchinterval()
    sys.setswitchinterval(seconds)
    try:
        yield
    finally:
        sys.setswitchinterval(before)


def _image_bytes(future: Future):
    """The writer's deferred data of a frame's depth message: its bytes once made, None (the
    message left out) if making the frame failed (the loop raises that error itself)."""
    def data():
        try:
            return future.result()[0]
        except Exception:  # noqa: BLE001 -- raised to the caller by the loop, at the arrival
            return None
    return data


@contextlib.contextmanager
def _unarrived_frames(writer, pending: list):
    """On the way out (the end, an interrupt or an error), the frames taken too late for any
    control step are written too, with no state: every frame rendered is recorded."""
    try:
        yield
    finally:
        for _, future in pending:
            try:
                result = future.result()[1]
            except Exception:  # noqa: BLE001 -- a frame that failed: the error is on its way
                continue
            writer.write_frame(result, None)


def simulate(
    scenario: Scenario,
    out_path: str | Path,
    *,
    robot: Robot | None = None,
    progress: Callable[[float], None] | None = None,
    reference: bool = False,
    live=None,
    overlap: bool = True,
    oracle: bool = False,
    process: bool | None = None,
    frames: ProcessFrames | None = None,
) -> SimulationSummary:
    """Run a scenario in closed loop and record it to ``out_path`` (an MCAP file).

    The file is written atomically; an interrupt (KeyboardInterrupt) or error closes the
    steps finished so far into a valid MCAP (metadata ``complete = false``) and propagates.

    Args:
        scenario: the ``Scenario``. out_path: the output MCAP. robot: optional pre-loaded robot.
        progress: called with the fraction done (0..1) about ten times a simulated second.
        reference: the plain renderer, noise and ground truth (``ClosedLoop``'s reference):
            the same recording, slower (and serial).
        live: a ``mjca.io.live.LiveServer`` that serves the recording's messages as they are
            written (paced at its ``speed``); None: the file only.
        overlap: each frame made in a thread beside the control steps up to its arrival (see
            the module); False makes it at the step it is taken. The same recording.
        oracle: an oracle run (``ClosedLoop``'s oracle): the obstacles' true surfaces
            perceived, each frame's result used at the step it is taken (no latency). It
            shows what the controller can reach with perfect perception (metadata
            ``oracle = true``).
        process: with ``overlap``, the frames made in a process of their own
            (``mjca.sim._frames.ProcessFrames``: no GIL shared with the control steps) rather
            than a thread; None: where the scenario lasts ``PROCESS_MIN_DURATION_S`` or more
            (the child's imports and set-up take a few seconds) and a core stands idle for it
            (``mjca.sim._frames.free_cores``: the cores less the other threads runnable now;
            on a machine loaded beyond its cores the two processes wait for each other, and
            the thread is faster). A daemonic process (a
            ``dask`` worker) and an oracle run use the thread. The same recording.
        frames: a frames process of this very ``Scenario`` object started beforehand
            (``mjca.sim._frames.frames_process(scenario, ...)`` with these arguments: its
            set-up then runs beside the caller's imports), used instead of starting one, and
            closed; None: ``simulate`` starts its own where ``process`` says so.

    Raises:
        ValueError: ``frames`` made for another ``Scenario`` object.
    """
    from ..io.output import SessionWriter, check_output_path
    from ..io.ros2_write import ROS2_SCHEMAS, Ros2Encoder

    try:
        out_path = check_output_path(out_path)
    except BaseException:
        if frames is not None:  # (handed over: closed whatever happens)
            frames.close()
        raise
    overlap = overlap and not reference
    # started first: the child's set-up (its own ClosedLoop) runs beside this one's
    if frames is not None:
        if frames.scenario is not scenario:
            frames.close()
            raise ValueError(f"frames: a frames process of scenario {frames.scenario.name!r}, not of this very "
                             f"Scenario object ({scenario.name!r})")
        child = frames
    else:
        child = frames_process(scenario, process=process, overlap=overlap, oracle=oracle)
    try:
        loop = ClosedLoop(scenario, robot, reference=reference, oracle=oracle)
    except BaseException:
        if child is not None:
            child.close()
        raise
    robot, controller, pipeline = loop.robot, loop.controller, loop.pipeline
    base = robot.urdf.base_link
    dt = loop.dt
    n_steps = int(round(scenario.duration / dt))
    period = scenario.camera.period
    frame_ticks = {int(round(k * period / dt)) for k in range(int(scenario.duration / period) + 1)}
    delay_ticks = 0 if oracle else max(0, int(round(scenario.camera.delay / dt)))
    encoder = Ros2Encoder()
    names = robot.joint_names
    lag = scenario.velocity_lag
    blend = 1.0 - math.exp(-dt / lag) if lag > 0 else 1.0
    q = loop.q0.copy()
    qd = np.zeros(robot.nq)
    pending: list[tuple[int, object]] = []
    min_clearance, collision, frames, steps = math.inf, False, 0, 0
    metadata = {
        "scenario": scenario.name,
        "scenario_file": str(scenario.source or ""),
        "seed": str(scenario.seed),
        "rho": repr(scenario.pipeline.rho),
        "simulated": "true",
    }
    if oracle:
        metadata["oracle"] = "true"

    schemas = {name: text.encode() for name, text in ROS2_SCHEMAS.items()}  # once: compared per message

    def raw(writer, topic, type_name, data, t):
        ns = int(round(t * 1e9))
        writer.write_raw(topic, type_name, "ros2msg", schemas[type_name], "cdr", data, ns, ns)

    made = child or ThreadFrames(loop, overlap)
    with _switch_interval(_OVERLAP_SWITCH_INTERVAL if overlap else None), made, SessionWriter(
        out_path,
        robot,
        camera_frame=CAMERA_FRAME,
        T_base_camera=loop.T_base_camera,
        params=scenario.pipeline,
        control_params=loop.control_params,
        input_file=str(scenario.source or scenario.name),
        metadata=metadata,
        live=live,
        compression=RECORDING_COMPRESSION,
    ) as writer, _unarrived_frames(writer, pending):
        raw(writer, SIM_TOPICS["tf_static"], "tf2_msgs/msg/TFMessage",
            encoder.tf_message(SIM_EPOCH, [(base, CAMERA_FRAME, loop.T_base_camera)]), SIM_EPOCH)
        made.wait_ready()  # the frames process's set-up (the first frame would wait for it anyway)
        for i in range(n_steps + 1):
            t = i * dt  # scenario time: the obstacles' paths
            stamp = SIM_EPOCH + t  # recording and controller time
            if i in frame_ticks:
                frame = made.submit(q.copy(), t, stamp)
                raw(writer, SIM_TOPICS["camera_info"], "sensor_msgs/msg/CameraInfo",
                    encoder.camera_info(stamp, CAMERA_FRAME, loop.intrinsics), stamp)
                raw(writer, SIM_TOPICS["depth"], "sensor_msgs/msg/Image", _image_bytes(frame), stamp)
                writer.write_proto(SIM_TOPICS["obstacles"], _obstacle_scene(scenario.obstacles, t, stamp, base), stamp)
                pending.append((i + delay_ticks, frame))
                frames += 1
            arrived, approaches = [], []
            while pending and pending[0][0] <= i:
                arrived.append(pending[0][1].result()[1])
                pending.pop(0)
                controller.update(arrived[-1])
                approaches.append(controller.approach)
            raw(writer, SIM_TOPICS["joints"], "sensor_msgs/msg/JointState",
                encoder.joint_state(stamp, names, q, qd), stamp)
            command = controller.step(stamp, q, q_stamp=stamp)
            state = command.state
            for result, approach in zip(arrived, approaches):  # a frame's state: that of the first step that uses it
                writer.write_frame(result, state, approach=approach, command=command)
            writer.write_command(stamp, names, command.qd, state)
            clearance, nearest, mesh, static, ee = loop.truth(q, t)
            touching = mesh is not None and mesh <= 0.0
            collision |= touching
            min_clearance = min(min_clearance, clearance)
            error = float(np.linalg.norm(ee - loop.task.desired(command.task_time)))
            sec, nsec = divmod(int(round(stamp * 1e9)), 1_000_000_000)
            writer.write_json(SIM_TOPICS["clearance"], "mjca.SimClearance", CLEARANCE_SCHEMA, {
                "timestamp": {"sec": sec, "nsec": nsec},
                "clearance_m": clearance if math.isfinite(clearance) else None,
                "nearest_obstacle": nearest,
                "mesh_clearance_m": mesh,
                "collision": bool(touching),
                "static_clearance_m": static if math.isfinite(static) else None,
                "ee_error_m": error,
                "end_effector": ee.tolist(),
                "task": scenario.task.type,
                "state": state,
                "avoid_entries": command.avoid_entries,
                "task_time_s": command.task_time,
                "protective_separation_m": command.protective_separation,
                "speed_scale": command.speed_scale,
                "closing_speed_mps": loop.closing_speed(q, qd, t, nearest),
            }, stamp)
            steps += 1
            # the arm: first-order velocity lag, integrated, inside its position limits
            qd += blend * (command.qd - qd)
            q_free = q + qd * dt
            q_next = np.clip(q_free, robot.lower, robot.upper)
            qd = np.where(q_next == q_free, qd, (q_next - q) / dt)
            q = q_next
            if progress is not None and i % max(1, int(0.1 / dt)) == 0:
                progress(i / max(1, n_steps))
    return SimulationSummary(out_path, frames, steps, True, min_clearance, collision, controller.avoid_entries)
