"""The cameras' motion trail, on a fake render whose answer is known by hand."""

from types import SimpleNamespace

import numpy as np
import pytest

from lit_safety.config import ConfigError
from lit_safety.data.collect_config import CollectConfig
from lit_safety.data.views import observe, render_views, view_grid

SCALE = 3.0  # px per metre, as the collector renders


class FakeEnv:
    """A 64 x 64 px render around the ego, which drives along +x; one bright 'car' pixel block.

    ``surface.origin`` is the world point of pixel (0, 0), so the ego sits at pixel (32, 32).
    """

    def __init__(self):
        self.vehicle = SimpleNamespace(position=np.array([0.0, 0.0]), heading=0.0)
        self.road = SimpleNamespace(vehicles=[self.vehicle])
        self.surface = SimpleNamespace(scaling=SCALE, origin=np.zeros(2))
        self.viewer = SimpleNamespace(sim_surface=self.surface)
        self.car = None  # world position of the bright block, or None

    def move_to(self, x: float) -> None:
        self.vehicle.position = np.array([x, 0.0])
        self.surface.origin = self.vehicle.position - 32 / SCALE
        self.surface.pos2pix = lambda px, py: tuple(
            int((v - o) * SCALE) for v, o in zip((px, py), self.surface.origin, strict=True)
        )

    def render(self) -> np.ndarray:
        image = np.zeros((64, 64, 3), np.uint8)
        if self.car is not None:
            c = ((self.car - self.surface.origin) * SCALE).round().astype(int)
            image[c[1] - 2 : c[1] + 3, c[0] - 2 : c[0] + 3] = 200
        return image


def front_pixel(grid: np.ndarray, world_offset) -> tuple[int, int]:
    """The front camera's pixel (row, col) nearest to an ego-frame offset (forward, lateral)."""
    d = np.linalg.norm(grid[0] - np.asarray(world_offset), axis=-1)
    return np.unravel_index(int(d.argmin()), d.shape)


def test_no_trail_gives_the_plain_views():
    env, grid = FakeEnv(), view_grid(16)
    env.move_to(0.0)
    env.car = np.array([6.0, 0.0])
    ego_px = np.array(env.surface.pos2pix(0.0, 0.0), dtype=float)
    np.testing.assert_array_equal(observe(env, grid), render_views(env.render(), ego_px, 0.0, grid))


def test_trail_shows_where_a_car_was_at_its_world_place():
    # frame 0: the ego at x=0, a car 8 m ahead. Frame 1: the ego moved 3 m, the car is gone.
    # With a trail weight of 0.25 the second frame shows the car faintly where it was in the
    # world, now 5 m ahead of the ego: 0.25 x 200 = 50, and black elsewhere
    env, grid = FakeEnv(), view_grid(31)
    env.move_to(0.0)
    env.car = np.array([8.0, 0.0])
    first = observe(env, grid, (0.25,))
    assert first[0][front_pixel(grid, (8.0, 0.0))].tolist() == [200, 200, 200]  # no past yet
    env.move_to(3.0)
    env.car = None
    second = observe(env, grid, (0.25,))
    assert second[0][front_pixel(grid, (5.0, 0.0))].tolist() == [50, 50, 50]
    assert second[0][front_pixel(grid, (8.0, 0.0))].tolist() == [0, 0, 0]  # not the old pixel
    assert second[0][front_pixel(grid, (15.0, 0.0))].tolist() == [0, 0, 0]


def test_trail_weights_age_and_a_new_road_forgets():
    # a car present now and 2 steps ago, absent 1 step ago: 200 - 0.3 x 200 = 140 now; a reset
    # (a new road object) starts without a past
    env, grid = FakeEnv(), view_grid(31)
    env.move_to(0.0)
    env.car = np.array([10.0, 0.0])
    observe(env, grid, (0.3, 0.1))
    env.car = None
    observe(env, grid, (0.3, 0.1))
    env.car = np.array([10.0, 0.0])
    now = observe(env, grid, (0.3, 0.1))
    assert now[0][front_pixel(grid, (10.0, 0.0))].tolist() == [140, 140, 140]
    env.road = SimpleNamespace(vehicles=[env.vehicle])
    env.car = None
    assert observe(env, grid, (0.3, 0.1))[0].max() == 0


def test_trail_weights_that_would_outshine_the_frame_are_refused():
    CollectConfig(out="x", motion_trail=[]).check()
    with pytest.raises(ConfigError, match="motion_trail"):
        CollectConfig(out="x", motion_trail=[0.7, 0.5]).check()
    with pytest.raises(ConfigError, match="motion_trail"):
        CollectConfig(out="x", motion_trail=[-0.1]).check()
