"""The ``mjca`` command line: thin click commands over the library."""

from __future__ import annotations

import click
import numpy as np

import mjca


@click.group(context_settings={"help_option_names": ["-h", "--help"], "show_default": True})
@click.version_option(mjca.__version__, prog_name="mjca")
def main() -> None:
    """Whole-body active collision avoidance for robot arms from depth vision.

    Turn depth frames of a robot working beside people into obstacle clouds, distances and
    repulsive joint forces.
    """


@main.command()
@click.option("--robot", "robot_name", default="panda", help="Bundled robot name or robot TOML path.")
@click.option("--gap", default=0.12, type=float, help="Sphere's distance from the wrist envelope, m.")
def demo(robot_name: str, gap: float) -> None:
    """Run the perception pipeline on a built-in rendered frame and print the result.

    The frame shows the robot at its home pose, a 5 cm sphere near its wrist and a floor, as a
    Kinect V2 would see it from 1.8 m; the true distance is known, so the output compares.
    """
    from mjca.sim.demo import demo_frame

    try:
        robot = mjca.Robot.load(robot_name)
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    frame = demo_frame(robot, gap=gap)
    pipeline = mjca.Pipeline(robot, frame.intrinsics, frame.T_base_camera)
    result = pipeline.process(frame.depth, frame.q, stamp=0.0)
    d = result.distance
    click.echo(f"robot {robot.name}: skeleton {', '.join(robot.skeleton_frames)}")
    click.echo("points after each stage: " + ", ".join(f"{k} {v}" for k, v in result.counts.items()))
    if d.obstacle_point is None:
        click.echo("no obstacle points left: distance inf")
        return
    fmt = lambda v: "[" + ", ".join(f"{x:+.3f}" for x in v) + "]"  # noqa: E731
    click.echo(f"minimum distance {d.distance:.4f} m (true {frame.true_distance:.4f} m) on segment {d.segment} "
               f"({robot.skeleton_frames[d.segment]} -> {robot.skeleton_frames[d.segment + 1]})")
    click.echo(f"obstacle point {fmt(d.obstacle_point)}, envelope point {fmt(d.surface_point)}, "
               f"skeleton point {fmt(d.robot_point)} (base frame, m)")
    magnitudes = np.linalg.norm(result.forces.forces, axis=1)
    click.echo("joint forces (N): " + ", ".join(f"{n} {m:.2f}" for n, m in zip(robot.skeleton_frames, magnitudes)))
    click.echo(f"frame processed in {1e3 * result.timings['total']:.1f} ms")


if __name__ == "__main__":  # pragma: no cover
    main()
