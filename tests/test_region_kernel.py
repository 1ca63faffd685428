"""VisibleRegion.contains_ranged with _prepare_kernels.in_region gives the numpy path's mask, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from refpts_env.fusion import align
from refpts_env.fusion.align import VisibleRegion
from refpts_env.kernels import prepare_kernels

KERNELS = prepare_kernels()
pytestmark = pytest.mark.skipif(KERNELS is None, reason="numba not installed")


def _both(monkeypatch: pytest.MonkeyPatch, region: VisibleRegion, xy: np.ndarray, rng: np.ndarray) -> tuple:
    """``contains_ranged`` with the kernel and on the numpy path (no kernels)."""
    got = region.contains_ranged(xy, rng)
    with monkeypatch.context() as m:
        m.setattr(align, "prepare_kernels", lambda: None)
        want = region.contains_ranged(xy, rng)
    return got, want


def _same(got: np.ndarray, want: np.ndarray) -> None:
    assert got.dtype == want.dtype == bool
    assert got.shape == want.shape
    assert np.array_equal(got, want)


@pytest.mark.parametrize("mount", [0.0, 90.0, -90.0, 180.0, -360.0, 360.0, 37.5])
@pytest.mark.parametrize("fov", [1.0, 90.0, 120.0, 359.9])
def test_random_points_match_numpy(monkeypatch: pytest.MonkeyPatch, mount: float, fov: float) -> None:
    rs = np.random.default_rng(7)
    region = VisibleRegion(range_m=60.0, fov_deg=fov, mount_yaw_deg=mount)
    xy = rs.uniform(-90.0, 90.0, (400, 2))
    rng = np.hypot(xy[:, 0], xy[:, 1])
    _same(*_both(monkeypatch, region, xy, rng))


def test_ties_on_range_and_fov_edges(monkeypatch: pytest.MonkeyPatch) -> None:
    """Points exactly on the range limit and on the field of view's edges (``<=``: inside)."""
    region = VisibleRegion(range_m=50.0, fov_deg=90.0, mount_yaw_deg=0.0)
    a = np.array([np.pi / 4, -np.pi / 4, 0.0, np.pi, -np.pi, np.nextafter(np.pi / 4, 1.0)])
    xy = np.stack([50.0 * np.cos(a), 50.0 * np.sin(a)], axis=1)
    rng = np.array([50.0, 50.0, 50.0, 49.0, np.nextafter(50.0, 60.0), 10.0])
    got, want = _both(monkeypatch, region, xy, rng)
    _same(got, want)
    assert got[0] and got[2] and not got[4]


def test_nan_empty_and_other_dtypes(monkeypatch: pytest.MonkeyPatch) -> None:
    """NaN bearings (the numpy path's np.mod) and ranges, no points, float32 ranges: the numpy path's answers."""
    region = VisibleRegion(range_m=30.0, fov_deg=120.0, mount_yaw_deg=10.0)
    xy = np.array([[1.0, np.nan], [5.0, 1.0], [np.inf, np.inf], [2.0, 0.0]])
    rng = np.array([1.0, 5.0, np.inf, np.nan])
    _same(*_both(monkeypatch, region, xy, rng))
    _same(*_both(monkeypatch, region, np.zeros((0, 2)), np.zeros(0)))
    xy = np.array([[3.0, 1.0], [40.0, 0.0]])
    _same(*_both(monkeypatch, region, xy, np.hypot(xy[:, 0], xy[:, 1]).astype(np.float32)))


def test_strided_ranges_and_all_around(monkeypatch: pytest.MonkeyPatch) -> None:
    rs = np.random.default_rng(3)
    xy = rs.uniform(-40.0, 40.0, (50, 2))
    rng = np.hypot(xy[:, 0], xy[:, 1])
    both = np.stack([rng, rng], axis=1)[:, 0]  # (a strided view)
    _same(*_both(monkeypatch, VisibleRegion(range_m=35.0, fov_deg=200.0, mount_yaw_deg=-45.0), xy, both))
    _same(*_both(monkeypatch, VisibleRegion(range_m=35.0, fov_deg=360.0), xy, rng))


def test_kernel_declines_a_wrap_for_np_mod() -> None:
    """A bearing sum outside the direct formula's range: the kernel says so (the caller takes np.mod)."""
    out = np.empty(2, bool)
    theta = np.array([0.1, 20.0])
    assert not KERNELS.in_region(theta, np.ones(2), 10.0, 0.0, 1.0, out)
    assert KERNELS.in_region(theta[:1], np.ones(1), 10.0, 0.0, 1.0, out[:1])
