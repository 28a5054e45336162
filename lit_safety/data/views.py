"""The cameras of the embedded default: heading-aligned crops of one ego-centred offscreen render.

The collector and the closed loop both see the road through these, so a member sees in closed
loop exactly what it was trained on. Crashed cars keep their colour: no colour leak.
"""

from __future__ import annotations

import weakref
from collections import deque
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from lit_safety.data.simulator import PX_PER_M

CAMERAS = ("Camera_Front", "Camera_Back", "Camera_Left", "Camera_Right", "Camera_Wide")
# (angle from heading, near, far, half width) in metres, per camera
VIEWS = {
    "Camera_Front": (0.0, -3.0, 27.0, 15.0),
    "Camera_Back": (np.pi, -3.0, 27.0, 15.0),
    "Camera_Left": (-np.pi / 2, -3.0, 17.0, 10.0),
    "Camera_Right": (np.pi / 2, -3.0, 17.0, 10.0),
    "Camera_Wide": (0.0, -30.0, 30.0, 30.0),
}


def view_grid(size: int) -> np.ndarray:
    """[cameras, size, size, 2] offsets (forward, lateral) in metres in the ego frame."""
    r = np.linspace(0.0, 1.0, size)
    grids = []
    for angle, near, far, half in VIEWS.values():
        depth = far - (far - near) * r[:, None]  # top row is far
        side = -half + 2 * half * r[None, :]
        d, s = np.broadcast_arrays(depth, side)
        c, n = np.cos(angle), np.sin(angle)
        grids.append(np.stack([d * c - s * n, d * n + s * c], axis=-1))
    return np.stack(grids)


def _as_tensor(frame: np.ndarray) -> torch.Tensor:
    """[1, 3, H, W] float: a render converted once, sampled now and by the next frames' trail."""
    return torch.from_numpy(frame).permute(2, 0, 1)[None].float()


def _sample(frame: torch.Tensor, centre_px: np.ndarray, heading: float, grid: np.ndarray):
    """[cameras, 3, S, S] float views of ``frame`` ([1, 3, H, W]) around ``centre_px``, and
    [cameras, S, S] whether each pixel lies inside the frame.
    """
    c, s = np.cos(heading), np.sin(heading)
    fwd, lat = grid[..., 0], grid[..., 1]
    px = centre_px[0] + PX_PER_M * (fwd * c - lat * s)
    py = centre_px[1] + PX_PER_M * (fwd * s + lat * c)
    h, w = frame.shape[-2:]
    norm = np.stack([px / (w - 1) * 2 - 1, py / (h - 1) * 2 - 1], axis=-1).astype(np.float32)
    img = frame.expand(len(grid), -1, -1, -1)
    out = F.grid_sample(img, torch.from_numpy(norm), mode="bilinear", align_corners=True)
    return out, torch.from_numpy((np.abs(norm) <= 1).all(-1))


def _to_images(views: torch.Tensor) -> np.ndarray:
    return views.round().clamp(0, 255).byte().permute(0, 2, 3, 1).numpy()


def render_views(frame: np.ndarray, ego_px: np.ndarray, heading: float, grid: np.ndarray):
    """Crop heading-aligned camera views out of one top-down render with ``grid_sample``."""
    return _to_images(_sample(_as_tensor(frame), ego_px, heading, grid)[0])


# per environment: its road (a reset makes a new one) and its latest renders, newest first
_PAST: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def observe(env, grid: np.ndarray, trail: Sequence[float] = ()) -> np.ndarray:
    """The camera views [cameras, size, size, 3] of the current frame.

    ``trail``: the weights of the renders 1, 2, ... policy steps before, blended in where they
    differ, so that one frame shows how everything moves, the ego included (a faint copy behind
    each car, as long exposure shows it). Static road marks are unchanged: the past renders are
    sampled at the same world points, with the current heading.
    """
    env = getattr(env, "unwrapped", env)
    ego = env.vehicle
    for v in env.road.vehicles:  # a crashed car would otherwise turn red: a colour leak
        v.color = (50, 200, 0) if v is ego else (100, 200, 255)
    image = _as_tensor(env.render())
    surface = env.viewer.sim_surface
    ego_px = np.array(surface.pos2pix(*ego.position), dtype=float)
    views, _ = _sample(image, ego_px, ego.heading, grid)
    if not trail:
        return _to_images(views)
    road, past = _PAST.get(env, (None, None))
    if road is not env.road or past.maxlen != len(trail):  # a new episode, or other weights
        road, past = env.road, deque(maxlen=len(trail))
        _PAST[env] = (road, past)
    mixed = views.clone()
    for weight, (frame, origin) in zip(trail, past, strict=False):
        centre = (ego.position - origin) * surface.scaling  # where the ego is now, in that render
        before, inside = _sample(frame, centre, ego.heading, grid)
        mixed += weight * (before - views) * inside[:, None]
    past.appendleft((image, np.array(surface.origin, dtype=float)))
    return _to_images(mixed)


def object_lines(ego, road, radius: float = 60.0) -> list[str]:
    """DeepAccident label lines ``cls x y z l w h yaw vx vy id n_lidar_pts visible``, ego frame."""
    c, s = np.cos(ego.heading), np.sin(ego.heading)
    to_ego = np.array([[c, s], [-s, c]])
    lines = [f"car 0 0 0 {ego.LENGTH} {ego.WIDTH} 1.5 0 {ego.speed:.3f} 0 -100 0 1"]
    for i, v in enumerate(road.vehicles):
        if v is ego or np.linalg.norm(v.position - ego.position) > radius:
            continue
        x, y = to_ego @ (v.position - ego.position)
        vx, vy = to_ego @ (v.velocity - ego.velocity)
        yaw = (v.heading - ego.heading + np.pi) % (2 * np.pi) - np.pi
        lines.append(
            f"car {x:.3f} {y:.3f} 0 {v.LENGTH} {v.WIDTH} 1.5 {yaw:.4f} {vx:.3f} {vy:.3f} {i} 0 1"
        )
    return lines
