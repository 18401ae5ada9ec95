"""The figures' layout (nothing hidden) and their resolution (``--dpi``)."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from click.testing import CliRunner
from matplotlib.backends.backend_agg import FigureCanvasAgg

from mjca.errors import InputError
from mjca.plot import DEFAULT_DPI, SessionSeries, commands_figure, plot_session, trajectory_figure
from mjca_cli.main import main
from recording_fixtures import ros_scene, write_bag


def series() -> SessionSeries:
    """A session's series by hand: a hexagon-like loop of the end-effector, seven commands."""
    s = SessionSeries.__new__(SessionSeries)
    t = np.linspace(0.0, 10.0, 300)
    s.t = t
    s.end_effector = np.c_[0.46 + 0.08 * np.cos(t), 0.08 * np.sin(t), 0.45 + 0.05 * np.sin(2 * t)]
    s.command_t = t
    s.commands = np.array([np.sin(t + k) for k in range(7)]).T
    s.names = [f"panda_joint{k}" for k in range(1, 8)]
    return s


def drawn(fig):
    FigureCanvasAgg(fig)
    fig.canvas.draw()
    return fig.canvas.get_renderer()


def test_the_trajectory_z_label_is_clear_of_the_colour_bar():
    fig = trajectory_figure(series())
    renderer = drawn(fig)
    ax3, colorbar = fig.axes
    label = ax3.zaxis.label
    assert label.get_text() == "z (m)" and label.get_visible()
    assert not label.get_window_extent(renderer).overlaps(colorbar.get_window_extent(renderer))


def test_the_commands_legend_is_beside_the_traces():
    fig = commands_figure(series())
    renderer = drawn(fig)
    (ax,) = fig.axes
    legend = ax.get_legend()
    assert [t.get_text() for t in legend.get_texts()] == series().names
    assert not legend.get_window_extent(renderer).overlaps(ax.get_window_extent(renderer))
    assert legend.get_window_extent(renderer).x0 > ax.get_window_extent(renderer).x1


def png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    folder = tmp_path_factory.mktemp("plot")
    bag = write_bag(folder / "rec", ros_scene(n_images=4).messages)
    out = folder / "rec.mjca.mcap"
    result = CliRunner().invoke(main, ["filter", str(bag), "-o", str(out), "--robot-meshes", "none"])
    assert result.exit_code == 0, result.output
    return out


def test_dpi_sets_the_resolution(session, tmp_path):
    assert DEFAULT_DPI == 150
    low = CliRunner().invoke(main, ["replay", str(session), "--plot", "-o", str(tmp_path / "a"), "--dpi", "60"])
    default = CliRunner().invoke(main, ["replay", str(session), "--plot", "-o", str(tmp_path / "b")])
    assert low.exit_code == 0 and default.exit_code == 0, low.output + default.output
    for name in ("distance.png", "commands.png"):
        w_low, h_low = png_size(tmp_path / "a" / name)
        w, h = png_size(tmp_path / "b" / name)
        # bbox_inches="tight" crops to the drawn content: the size goes with the dpi within a few px
        assert abs(w / w_low - 150 / 60) < 0.05 and abs(h / h_low - 150 / 60) < 0.05, (name, w, w_low, h, h_low)
    assert "--dpi" in CliRunner().invoke(main, ["replay", "--help"]).output
    assert "150" in CliRunner().invoke(main, ["replay", "--help"]).output
    bad = CliRunner().invoke(main, ["replay", str(session), "--plot", "--dpi", "0"])
    assert bad.exit_code == 2
    with pytest.raises(InputError, match="dpi"):
        plot_session(session, tmp_path / "c", dpi=float("nan"))
