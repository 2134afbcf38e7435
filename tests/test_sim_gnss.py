"""GNSS errors match the configuration in open sky; NLOS and outages happen only behind buildings."""

import numpy as np
import pytest

from graphloc.config.sim import GnssConfig
from graphloc.sim.gnss import simulate_gnss, sky_view_factor
from graphloc.sim.meshes import Mesh, box, material
from graphloc.sim.world import World


def _open_sky_cfg(**kw):
    return GnssConfig(rate_hz=1.0, pseudorange_gm_sigma=0.0, **kw)


def test_open_sky_errors_match_reported_covariance():
    cfg = _open_sky_cfg(pseudorange_sigma=1.2)
    ant = lambda t: np.column_stack([t * 5.0, np.zeros_like(t), np.full_like(t, 1.7)])  # noqa: E731
    g = simulate_gnss(None, ant, 4000.0, cfg, np.random.default_rng(4))
    assert g.fix.all() and (g.n_nlos == 0).all()
    e = g.enu - g.truth
    # normalised squared errors: mean 1 per axis when the covariance is the true one
    for k in range(3):
        nees = e[:, k] ** 2 / g.cov[:, k, k]
        assert abs(nees.mean() - 1.0) < 0.1, (k, nees.mean())
    # and the horizontal error scales with the configured pseudorange sigma
    g2 = simulate_gnss(None, ant, 4000.0, _open_sky_cfg(pseudorange_sigma=2.4), np.random.default_rng(4))
    r = np.std(g2.enu[:, 0] - g2.truth[:, 0]) / np.std(e[:, 0])
    assert abs(r - 2.0) < 0.05


def test_gauss_markov_error_is_time_correlated():
    cfg = GnssConfig(rate_hz=5.0, pseudorange_sigma=0.1, pseudorange_gm_sigma=2.0, pseudorange_gm_tau_s=60.0)
    ant = lambda t: np.column_stack([t, t * 0, t * 0 + 1.7])  # noqa: E731
    g = simulate_gnss(None, ant, 600.0, cfg, np.random.default_rng(1))
    e = g.enu[:, 0] - g.truth[:, 0]
    lag1 = np.corrcoef(e[:-5], e[5:])[0, 1]  # 1 s apart
    assert lag1 > 0.9


@pytest.fixture(scope="module")
def canyon():
    """A 12 m wide street between 30 m blocks for x in [0, 200]; beyond x = 380 the walls are below the mask."""
    parts = [box(np.array([250.0, 0.0, -1.0]), (800.0, 300.0, 1.0), 0.0, material("asphalt"), 0)]
    for i, x in enumerate(np.arange(10.0, 200.0, 20.0)):
        for side in (-1, 1):
            parts.append(box(np.array([x, side * 16.0, 0.0]), (19.5, 20.0, 30.0), 0.0, material("facade"), 1 + 2 * i + (side > 0)))
    return World(Mesh.concat(parts))


def test_nlos_and_outages_only_where_buildings_block(canyon):
    cfg = GnssConfig(rate_hz=2.0, n_satellites=14, nlos_receive_prob=0.5)
    speed = 5.0
    ant = lambda t: np.column_stack([t * speed - 40.0, np.zeros_like(t), np.full_like(t, 1.7)])  # noqa: E731
    g = simulate_gnss(canyon, ant, 110.0, cfg, np.random.default_rng(3))
    x = g.truth[:, 0]
    inside = (x > 20) & (x < 190)
    open_ = x > 200 + 30 / np.tan(np.radians(cfg.elevation_mask_deg))
    assert inside.sum() > 50 and open_.sum() > 10
    # open sky: every satellite in view, no reflection, always a fix
    assert np.all(g.n_los[open_] == cfg.n_satellites)
    assert np.all(g.n_nlos[open_] == 0) and np.all(g.fix[open_])
    assert np.all(g.sky_view[open_] > 0.99)
    # canyon: most of the sky is gone, NLOS appears, fixes fail
    assert np.all(g.sky_view[inside] < 0.6)
    assert np.mean(g.n_los[inside]) < 0.6 * cfg.n_satellites
    assert np.any(g.n_nlos[inside] > 0)
    assert set(g.reason[~g.fix]) <= {"too few satellites"}
    # with reflections never tracked, a fix exists exactly where enough satellites are in view
    g0 = simulate_gnss(canyon, ant, 110.0, cfg.model_copy(update={"nlos_receive_prob": 0.0}), np.random.default_rng(3))
    assert np.array_equal(~g0.fix, g0.n_los < cfg.min_satellites)
    assert (~g0.fix[inside]).sum() > 10 and (~g0.fix[open_]).sum() == 0
    err_in = np.linalg.norm((g.enu - g.truth)[inside & g.fix, :2], axis=1)
    err_open = np.linalg.norm((g.enu - g.truth)[open_, :2], axis=1)
    if len(err_in):
        assert np.median(err_in) > np.median(err_open)


def test_sky_view_factor(canyon):
    cfg = GnssConfig()
    pts = np.array([[100.0, 0.0, 1.7], [450.0, 0.0, 1.7]])
    svf = sky_view_factor(canyon, pts, cfg)
    # 30 m walls 6 m away on both sides: the open sky is the strip above ~atan(6/30)
    assert svf[1] == pytest.approx(1.0)
    assert 0.05 < svf[0] < 0.45


def test_denied_window():
    cfg = GnssConfig(rate_hz=1.0)
    g = simulate_gnss(None, lambda t: np.column_stack([t, t * 0, t * 0]), 100.0, cfg, np.random.default_rng(0),
                      denied_fn=lambda t: (t >= 30) & (t < 50))
    assert (~g.fix).sum() == 20 and set(g.reason[~g.fix]) == {"denied (configured outage)"}
