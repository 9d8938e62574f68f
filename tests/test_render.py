"""The frame writers and the scene decoration of mjxnav.render, on a synthetic flight (no training)."""

import pytest
import jax
import numpy as np
from PIL import Image

from helpers.images import assert_png
from mjxnav.sim import arena
from mjxnav.cli import render as render_cli
from mjxnav.viz import render
from mjxnav.config import EnvConfig


def _flight(steps: int = 30) -> render.Flight:
    layout = jax.tree_util.tree_map(np.asarray, arena.scenario("env2"))
    start, goal = layout.start, layout.goal
    xy = start + np.linspace(0, 1, steps + 1)[:, None] * (goal - start)
    position = np.concatenate([xy, np.ones((steps + 1, 1))], axis=-1)
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (steps + 1, 1))
    ranges = np.full((steps + 1, 417), 5.0)
    ranges[:, 100:300] = 2.0
    return render.Flight(layout=layout, position=position, quat=quat, ranges=ranges,
                         outcome="success", reached_step=steps - 5, control_period_s=0.02)


def test_frame_instants():
    flight = _flight(30)
    instants = render.frame_instants(flight, fps=25.0, hover_s=0.04)
    assert instants[0] == 0 and instants[-1] == 27 and np.all(np.diff(instants)[:-1] == 2)
    assert render.frame_instants(flight, fps=50.0, hover_s=None)[-1] == 30


@pytest.mark.slow
def test_matplotlib_video_and_still(tmp_path, monkeypatch):
    flight = _flight(12)
    cfg = EnvConfig()
    gif, used, notes = render.render(flight, cfg, tmp_path / "f.gif", renderer="matplotlib", fps=25)
    assert used == "matplotlib" and not notes
    with Image.open(gif) as image:
        assert image.n_frames == len(render.frame_instants(flight, 25.0, 1.0))
    png, _, _ = render.render(flight, cfg, tmp_path / "f.png", renderer="matplotlib")
    assert_png(png)
    # Without an MP4 encoder, a GIF is written beside the requested file and the note says so.
    monkeypatch.setattr(render, "ffmpeg_executable", lambda: None)
    path, _, notes = render.render(flight, cfg, tmp_path / "f.mp4", renderer="matplotlib")
    assert path == tmp_path / "f.gif" and "no MP4 encoder" in notes


def test_mujoco_failure_falls_back(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("no GL here")
        yield  # pragma: no cover

    monkeypatch.setattr(render, "mujoco_frames", broken)
    path, used, notes = render.render(_flight(4), EnvConfig(), tmp_path / "f.png", renderer="auto")
    assert used == "matplotlib" and "no GL here" in notes and path.is_file()


def test_scene_decoration_without_gl():
    """The beams and the path go into the mjvScene (no GL context needed to fill a scene)."""
    import mujoco

    flight = _flight(10)
    cfg = EnvConfig()
    model = mujoco.MjModel.from_xml_string(arena.to_mjcf(flight.layout))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    scene = mujoco.MjvScene(model, maxgeom=2000)
    mujoco.mjv_updateScene(model, data, mujoco.MjvOption(), None, mujoco.MjvCamera(),
                           mujoco.mjtCatBit.mjCAT_ALL, scene)
    before = scene.ngeom
    render.decorate_scene(scene, flight, 10, cfg, beam_every=4)
    assert scene.ngeom == before + len(range(0, 417, 4)) + 10
    assert scene.geoms[before].type == mujoco.mjtGeom.mjGEOM_LINE


def test_render_cli_rejects_bad_input(capsys):
    assert render_cli.main(["--policy", "x", "--out", "a.avi"]) == 2
    assert render_cli.main(["--policy", "x", "--scenario", "moon"]) == 2
    assert "error" in capsys.readouterr().err
