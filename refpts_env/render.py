"""Bird's-eye rendering: a pure function of a frame record and the static map.

``render_frame(record, lanes, agent)`` draws, around one agent: roads and buildings, ground
truth, the agent's own detections, reference points received (coloured by sender, faded by
age), fused tracks with ids and velocity arrows, the trajectory its policy planned, the
communication range, and a panel with bytes per frame and packets lost. It reads only the
record (:class:`~refpts_env.frame.FrameRecord`) and the lane geometry; it changes nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from refpts_env.frame import FrameRecord
from refpts_env.geometry import box_corners, local_to_world_xy, rotate_xy
from refpts_env.types import LaneGeometry, WorldState

# Sender colours (RGB); the ego is always green.
_PALETTE = (
    (230, 25, 75),
    (60, 180, 75),
    (0, 130, 200),
    (245, 130, 48),
    (145, 30, 180),
    (70, 240, 240),
    (240, 50, 230),
    (210, 245, 60),
    (250, 190, 190),
    (0, 128, 128),
)
_BG = (236, 236, 232)
_ROAD = (120, 120, 124)
_MARK = (200, 200, 200)
_BUILDING = (165, 120, 90)


@dataclass(frozen=True)
class View:
    """World-to-pixel mapping centred on a point (north up).

    Attributes:
        cx: world x of the image centre.
        cy: world y of the image centre.
        scale: pixels per metre.
        width: image width in pixels.
        height: image height in pixels.
    """

    cx: float
    cy: float
    scale: float = 5.0
    width: int = 960
    height: int = 640

    def px(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) world points -> (N, 2) pixel coordinates."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        u = (xy[:, 0] - self.cx) * self.scale + self.width / 2
        v = self.height / 2 - (xy[:, 1] - self.cy) * self.scale
        return np.stack([u, v], axis=1)


def _poly(draw: ImageDraw.ImageDraw, view: View, corners: np.ndarray, **kw: object) -> None:
    pts = [tuple(p) for p in view.px(corners)]
    draw.polygon(pts, **kw)


def _font(size: int) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1
        return ImageFont.load_default()


def ego_view(world: WorldState, agent: int, view_m: float = 190.0, width: int = 960, height: int = 640) -> View:
    """The view :func:`render_frame` uses: north up, looking ahead of the ego (it sits 30 % off centre)."""
    row = int(world.agent_rows[agent])
    if row >= 0:
        look = 0.3 * view_m * np.array([np.cos(world.yaw[row]), np.sin(world.yaw[row])])
        c = world.pos[row, :2] + look
    else:
        c = world.pos[:, :2].mean(axis=0) if len(world) else np.zeros(2)
    return View(float(c[0]), float(c[1]), scale=width / view_m, width=width, height=height)


def panel_lines(record: FrameRecord, agent: int) -> list[str]:
    """The panel's text for ``agent``: bytes, packets, fusion counts and tracks of this frame."""
    a = record.agents[agent]
    lines = []
    c = a.comm
    if c:
        lines.append(f"rx {c.get('bytes_received', 0):6d} B/frame  tx {c.get('bytes_sent', 0):6d} B/frame (on air)")
        lines.append(
            f"packets lost {c.get('packets_lost', 0):3d}  rejected {c.get('rejected_total', 0):3d}"
            f"  age {c.get('aoi_mean_s', 0.0):.2f}s"
        )
    if a.fused is not None:
        s = dict(a.fused.stats)
        lines.append(
            f"own {s.get('n_own', 0)}  recv {s.get('n_received', 0)}  matched {s.get('n_matched', 0)}"
            f"  added {s.get('n_added', 0)}"
        )
    if a.tracks is not None:
        lines.append(f"tracks {len(a.tracks.objects)}")
    return lines


def _draw_map(draw: ImageDraw.ImageDraw, view: View, lanes: LaneGeometry, world: WorldState) -> None:
    """Roads (lane centre lines at their widths), lane marks and buildings."""
    for line, width in zip(lanes.centerlines, lanes.widths, strict=True):
        pts = [tuple(p) for p in view.px(line)]
        if len(pts) >= 2:
            draw.line(pts, fill=_ROAD, width=max(1, round(float(width) * view.scale)), joint="curve")
    for line in lanes.centerlines:
        pts = [tuple(p) for p in view.px(line)]
        if len(pts) >= 2:
            draw.line(pts, fill=_MARK, width=1)
    for poly in world.occluders:
        _poly(draw, view, poly, fill=_BUILDING, outline=(110, 80, 60))


def _draw_truth(draw: ImageDraw.ImageDraw, view: View, world: WorldState, row: int) -> None:
    """Ground truth: light boxes, dark outlines (visible on the road grey); connected blue, the followed agent green."""
    if not len(world):
        return
    corners = box_corners(world.pos[:, :2], world.yaw, world.size[:, 0], world.size[:, 1])
    for k in range(len(world)):
        if k == row:
            fill = (40, 170, 70, 255)
        elif world.is_agent[k]:
            fill = (60, 110, 220, 230)
        else:
            fill = (245, 245, 240, 255)
        _poly(draw, view, corners[k], fill=fill, outline=(30, 30, 30))


def _draw_perception(draw: ImageDraw.ImageDraw, view: View, record: FrameRecord, agent: int) -> None:
    """The agent's own detections, the reference points it received, its tracks and its plan."""
    world = record.world
    a = record.agents[agent]
    true_pose = world.agent_pose(agent)
    small = _font(11)
    # Own detections (sensor frame = true pose): orange crosses.
    dets = a.detections
    if dets is not None and len(dets):
        for u, v in view.px(local_to_world_xy(dets.pos[:, :2], true_pose)):
            draw.line([(u - 4, v - 4), (u + 4, v + 4)], fill=(255, 140, 0), width=2)
            draw.line([(u - 4, v + 4), (u + 4, v - 4)], fill=(255, 140, 0), width=2)
    # Received reference points, coloured by sender, faded by age.
    for rec in a.received:
        if len(rec.objects) == 0:
            continue
        col = _PALETTE[rec.sender % len(_PALETTE)]
        age = max(0.0, float(world.time - rec.measured_at))
        alpha = int(255 * max(0.25, 1.0 - age / 0.6))
        for u, v in view.px(local_to_world_xy(rec.objects.pos[:, :2], rec.sender_pose)):
            draw.ellipse([u - 5.0, v - 5.0, u + 5.0, v + 5.0], outline=(*col, alpha), width=3)
    # Fused tracks (believed world frame): cyan outlines, ids, velocity arrows.
    tr = a.tracks
    if tr is not None and len(tr.objects):
        o = tr.objects
        corners = box_corners(o.pos[:, :2], o.yaw, np.maximum(o.size[:, 0], 1.0), np.maximum(o.size[:, 1], 0.8))
        tips = o.pos[:, :2] + o.vel
        for k in range(len(o)):
            _poly(draw, view, corners[k], outline=(0, 200, 220, 255), width=2)
            p0, p1 = view.px(np.stack([o.pos[k, :2], tips[k]]))
            draw.line([tuple(p0), tuple(p1)], fill=(0, 150, 170), width=2)
            draw.text((p0[0] + 5, p0[1] - 14), str(int(tr.ids[k])), fill=(0, 90, 110), font=small)
    # The plan that drove this step (agent frame when it was made; drawn from the current true pose).
    plan = None if a.decision is None else a.decision.plan
    if plan is not None and len(plan):
        pts = local_to_world_xy(np.vstack([[0.0, 0.0], plan]), true_pose)
        draw.line([tuple(p) for p in view.px(pts)], fill=(220, 0, 160), width=3)


def render_frame(
    record: FrameRecord, lanes: LaneGeometry, agent: int, view_m: float = 190.0, title: str = ""
) -> np.ndarray:
    """Draw one frame around possible agent ``agent``.

    Args:
        record: the frame (``env.record``).
        lanes: the static road (``env.static_map()``).
        agent: index into ``possible_agents``.
        view_m: width of the view in metres.
        title: first words of the panel (e.g. the scenario name).

    Returns:
        (H, W, 3) uint8 RGB image.
    """
    world = record.world
    row = int(world.agent_rows[agent])
    w, h = 960, 640
    view = ego_view(world, agent, view_m, w, h)
    centre = world.pos[row, :2] if row >= 0 else np.array([view.cx, view.cy])
    img = Image.new("RGB", (w, h), _BG)
    draw = ImageDraw.Draw(img, "RGBA")
    _draw_map(draw, view, lanes, world)
    if row >= 0 and record.comm_range_m is not None:  # communication range
        c = view.px(centre[None])[0]
        r = record.comm_range_m * view.scale
        draw.ellipse([c[0] - r, c[1] - r, c[0] + r, c[1] + r], outline=(90, 140, 220, 160), width=2)
    _draw_truth(draw, view, world, row)
    if row >= 0 and record.pipeline == "full":
        _draw_perception(draw, view, record, agent)
    if row >= 0:  # heading arrow
        d = rotate_xy(np.array([[6.0, 0.0]]), world.agent_pose(agent).yaw)[0]
        p0, p1 = view.px(np.stack([centre, centre + d]))
        draw.line([tuple(p0), tuple(p1)], fill=(20, 90, 40), width=3)
    _draw_panel(
        draw, [f"{title}  t={world.time:5.1f}s  frame {record.index}".strip(), *panel_lines(record, agent)], w, h
    )
    return np.asarray(img, dtype=np.uint8)


def _draw_panel(draw: ImageDraw.ImageDraw, lines: list[str], w: int, h: int) -> None:
    font = _font(13)
    box_h = 18 * len(lines) + 10
    draw.rectangle([8, 8, 420, 8 + box_h], fill=(255, 255, 255, 215), outline=(60, 60, 60))
    for k, text in enumerate(lines):
        draw.text((16, 13 + 18 * k), text, fill=(20, 20, 20), font=font)
    legend = (
        "green ego  blue connected  white truth  brown buildings  x own detection  "
        "o received via V2V (colour = sender)  cyan fused tracks  magenta plan"
    )
    draw.rectangle([0, h - 20, w, h], fill=(255, 255, 255, 200))
    draw.text((8, h - 17), legend, fill=(40, 40, 40), font=_font(11))


def save_animation(frames: list[np.ndarray], path: str, fps: float = 5.0) -> None:
    """Write frames to a GIF (Pillow) or MP4 (imageio-ffmpeg, if installed), chosen by extension."""
    if path.endswith(".mp4"):
        try:
            import imageio.v2 as imageio
        except ImportError as e:  # pragma: no cover - optional
            raise RuntimeError("writing MP4 needs `pip install imageio imageio-ffmpeg`; use a .gif path") from e
        imageio.mimsave(path, frames, fps=fps)
        return
    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0, optimize=True)
