"""Bird's-eye rendering on both backends, and the CLI ``render`` command writing a GIF."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import keep_all
from PIL import Image

from refpts_env import cli
from refpts_env.env import RefPtsParallelEnv
from refpts_env.geometry import local_to_world_xy
from refpts_env.render import _PALETTE, View, ego_view, render_frame

EGO_GREEN = (40, 170, 70)
TRACK_CYAN = (0, 200, 220)
DET_ORANGE = (255, 140, 0)


def _count(img: np.ndarray, rgb: tuple[int, int, int]) -> int:
    return int(np.all(img == np.array(rgb, np.uint8), axis=2).sum())


def _view(env: RefPtsParallelEnv, img: np.ndarray) -> View:
    """The renderer's mapping for the first ego (190 m wide, looking ahead of it)."""
    h, wd = img.shape[:2]
    return ego_view(env.world, _ego(env), 190.0, wd, h)


def _ego(env: RefPtsParallelEnv) -> int:
    return env.possible_agents.index(env.ego_agents[0])


def _step(env: RefPtsParallelEnv, frames: int) -> None:
    for _ in range(frames):
        env.step(keep_all(env))


@pytest.mark.parametrize(("scenario", "backend"), [("occluded_stop", "sumo"), ("highway", "highway_env")])
def test_render_shows_ego_tracks_detections_and_received_points(make_env, scenario: str, backend: str) -> None:
    env = make_env(scenario, render_mode="rgb_array", backend=backend, duration_s=4.0)
    env.reset(seed=0)
    _step(env, 8)
    img = env.render()
    assert isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    h, w = img.shape[:2]
    assert h >= 200 and w >= 200
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 20  # not a blank canvas
    # The ego (green) is drawn where the view puts it: 30 % of the width behind the centre.
    ys, xs = np.nonzero(np.all(img == np.array(EGO_GREEN, np.uint8), axis=2))
    assert xs.size > 20
    ego_row = int(env.world.agent_rows[_ego(env)])
    eu, ev = _view(env, img).px(env.world.pos[ego_row, :2][None])[0]
    assert abs(np.median(xs) - eu) < 15 and abs(np.median(ys) - ev) < 15
    assert abs(eu - 0.2 * w) < 30, "heading east, the ego sits left of centre to show what is ahead"
    # Fused tracks (cyan outlines) and own detections (orange crosses) are drawn, near where they are.
    ego = _ego(env)
    a = env.record.agents[ego]
    assert len(a.tracks.objects) > 0 and len(a.detections) > 0
    assert _count(img, TRACK_CYAN) > 50 and _count(img, DET_ORANGE) > 10
    view = _view(env, img)
    uv = view.px(local_to_world_xy(a.detections.pos[:, :2], env.world.agent_pose(ego)))
    oy, ox = np.nonzero(np.all(img == np.array(DET_ORANGE, np.uint8), axis=2))
    dist = np.min(np.hypot(ox[:, None] - uv[None, :, 0], oy[:, None] - uv[None, :, 1]), axis=1)
    assert np.all(dist <= 8.0)  # every orange pixel belongs to a cross (4 px arms, 2 px wide) at a detection
    # Rendering changes nothing: the same frame renders identically, and env.render() is the pure function.
    np.testing.assert_array_equal(env.render(), img)
    np.testing.assert_array_equal(render_frame(env.record, env.static_map(), ego, title=env.cfg.name), img)


def test_received_points_are_drawn_in_the_sender_colour_where_they_are(make_env) -> None:
    env = make_env("highway", render_mode="rgb_array", backend="highway_env", duration_s=4.0)
    env.reset(seed=0)
    _step(env, 8)
    rec0, ego = env.record, _ego(env)
    received = [r for r in rec0.agents[ego].received if len(r.objects)]
    assert received
    full = env.render()
    # The same frame without the received reference points: the difference is exactly their rings.
    agents = tuple(dataclasses.replace(a, received=()) for a in rec0.agents)
    bare = render_frame(dataclasses.replace(rec0, agents=agents), env.static_map(), ego, title=env.cfg.name)
    diff = np.any(full != bare, axis=2)
    assert diff.sum() > 30
    view = _view(env, full)
    dy, dx = np.nonzero(diff)
    checked = set()
    for rec in received:
        uv = view.px(local_to_world_xy(rec.objects.pos[:, :2], rec.sender_pose))
        near = np.min(np.hypot(dx[:, None] - uv[None, :, 0], dy[:, None] - uv[None, :, 1]), axis=1) <= 5.0
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < view.width) & (uv[:, 1] >= 0) & (uv[:, 1] < view.height)
        if not inside.any() or not near.any():
            continue
        # Pixels of this sender's rings lean to the sender's palette colour (blended by age).
        colours = full[dy[near], dx[near]].astype(float)
        pal = np.array(_PALETTE[rec.sender % len(_PALETTE)], float)
        others = [np.array(c, float) for k, c in enumerate(_PALETTE) if k != rec.sender % len(_PALETTE)]
        d_own = np.linalg.norm(colours - pal, axis=1)
        d_other = np.min([np.linalg.norm(colours - c, axis=1) for c in others], axis=0)
        assert np.median(d_own) < np.median(d_other), rec.sender
        checked.add(rec.sender)
    assert len(checked) >= 2  # several senders, each in its own colour
    # Every changed pixel is on a ring around some received point.
    all_uv = np.vstack([view.px(local_to_world_xy(r.objects.pos[:, :2], r.sender_pose)) for r in received])
    dist = np.min(np.hypot(dx[:, None] - all_uv[None, :, 0], dy[:, None] - all_uv[None, :, 1]), axis=1)
    assert np.all(dist <= 7.0)  # rings of radius 5 px, 3 px wide


def test_ground_truth_pipeline_renders_no_tracks_and_render_mode_none_renders_nothing(make_env) -> None:
    env = make_env("occluded_stop", render_mode="rgb_array", pipeline="ground_truth", duration_s=2.0)
    env.reset(seed=0)
    _step(env, 3)
    img = env.render()
    assert img.shape[2] == 3 and _count(img, EGO_GREEN) > 20
    assert _count(img, TRACK_CYAN) == 0 and _count(img, DET_ORANGE) == 0  # nothing perceived to draw
    env.close()
    quiet = make_env("occluded_stop", duration_s=2.0)
    quiet.reset(seed=0)
    assert quiet.render() is None
    with pytest.raises(ValueError, match="rgb_array"):
        quiet.render("human")


def test_cli_render_writes_a_gif_with_one_frame_per_env_frame(tmp_path, capsys) -> None:
    out = tmp_path / "x.gif"
    rc = cli.main(["render", "--scenario", "occluded_stop", "--seconds", "3", "--out", str(out)])
    assert rc in (0, None)
    assert "(16 frames)" in capsys.readouterr().out  # the reset frame + 3 s at 5 Hz
    with Image.open(out) as gif:
        assert gif.format == "GIF"
        assert gif.n_frames == 16
        assert gif.size == (960, 640)
        gif.seek(gif.n_frames - 1)
        last = np.asarray(gif.convert("RGB"))
    assert _count(last, EGO_GREEN) > 20  # the ego is still in view at the end
