"""Simulation around the pipeline: depth rendering of robot scenes (Open3D ray casting).

The renderer is imported on first use: ``mjca.sim._bundled`` (the bundled scenarios' names,
for ``mjca simulate --help``) needs no Open3D."""

__all__ = ["DepthRenderer", "robot_meshes_base"]


def __getattr__(name: str):
    if name in __all__:
        from . import render

        return getattr(render, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
