"""mjca: whole-body (multi-joint) active collision avoidance of a robot arm from depth vision.

The stages of the method, one module each (see ``../shared/SPEC.md``)::

    camera      depth image -> camera-frame points (SPEC 1), flying-pixel filter
    cloud       crop, voxel grid, statistical outlier removal (SPEC 2)
    robot       URDF + TOML configuration -> kinematics, skeleton, envelopes (SPEC 3-4)
    selffilter  remove the robot's own points (SPEC 3)
    distance    point-to-skeleton distance (SPEC 4)
    forces      repulsive forces at the skeleton joints (SPEC 5-6)
    pipeline    one depth frame + q -> obstacles, distance, forces (SPEC 1-6)
    control     forces -> smooth joint velocity commands (SPEC 7)

Around them: ``mjca.io`` (MCAP recordings in and out), ``mjca.sim`` (rendered Kinect
sessions in closed loop), ``mjca.evaluate`` and ``mjca.plot``.
"""

import importlib

# Each public name and the module that defines it. They load on first use (PEP 562), so that
# ``import mjca`` (and ``mjca --help``, or ``mjca evaluate``, which needs no point clouds) does
# not pay for Open3D, Pinocchio and the compiled kernels it does not touch.
_EXPORTS = {
    "camera": ("CameraIntrinsics", "depth_to_points", "flying_pixel_mask"),
    "cloud": ("crop_mask", "isolated_point_mask", "mean_neighbor_distances", "statistical_outlier_mask",
              "voxel_downsample"),
    "control": ("STATES", "Command", "ControlParams", "Controller", "HoldTask", "PolygonTask", "SavitzkyGolay",
                "TrajectoryTask", "limit_joint_velocity", "repulsive_torque", "savgol_coefficients"),
    "distance": ("DistanceResult", "PosedPayloads", "skeleton_distance"),
    "errors": ("InputError", "MjcaError", "OutputPathError", "RecordingError"),
    "forces": ("JointForces", "joint_forces", "merge_forces", "repulsion_magnitude", "split_force"),
    "params": ("PipelineParams",),
    "payload": ("Payload",),
    "pipeline": ("FrameResult", "Pipeline"),
    "robot": ("Robot", "RobotConfig", "bundled_robots"),
    "selffilter": ("SelfFilter", "remove_robot"),
    "transforms": ("look_at", "transform_points"),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

__version__ = "0.1.0"

__all__ = sorted(_MODULE_OF)


def __getattr__(name: str):
    """A public name (from its module) or a subpackage (``mjca.sim``), imported on first use."""
    module = _MODULE_OF.get(name)
    if module is not None:
        value = getattr(importlib.import_module(f".{module}", __name__), name)
    elif not name.startswith("__"):
        try:
            value = importlib.import_module(f".{name}", __name__)
        except ModuleNotFoundError as exc:
            if exc.name != f"{__name__}.{name}":
                raise
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_MODULE_OF))
