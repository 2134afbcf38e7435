import numpy as np
import pytest
from pyproj import Transformer

from graphloc.geo import Datum, haversine_bearing, haversine_distance


def test_round_trip_under_1mm_at_10km():
    d = Datum(60.17, 24.94, 20.0)
    rng = np.random.default_rng(1)
    e, n, u = rng.uniform(-10_000, 10_000, 200), rng.uniform(-10_000, 10_000, 200), rng.uniform(-50, 200, 200)
    llh = d.to_geodetic(e, n, u)
    back = d.to_enu(llh[:, 0], llh[:, 1], llh[:, 2])
    assert np.max(np.abs(back - np.column_stack([e, n, u]))) < 1e-3


def test_enu_matches_ecef_rotation():
    """Check the PROJ pipeline against textbook ECEF -> ENU rotation, independently computed."""
    lat0, lon0, h0 = 42.3758, -71.1474, 10.0
    d = Datum(lat0, lon0, h0)
    ecef = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    lat, lon, h = 42.3800, -71.1400, 35.0
    x0 = np.array(ecef.transform(lon0, lat0, h0))
    x = np.array(ecef.transform(lon, lat, h))
    la, lo = np.radians(lat0), np.radians(lon0)
    R = np.array([[-np.sin(lo), np.cos(lo), 0],
                  [-np.sin(la) * np.cos(lo), -np.sin(la) * np.sin(lo), np.cos(la)],
                  [np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)]])
    assert np.allclose(d.to_enu(lat, lon, h), R @ (x - x0), atol=1e-3)


def test_numpy_scalars_do_not_break_datum():
    # numpy 2 scalars print as np.float64(...), which PROJ would silently ignore
    d = Datum(np.float64(48.136), np.float64(10.07), np.float64(0.0))
    assert np.allclose(d.to_enu(48.136, 10.07, 0.0), 0.0, atol=1e-6)
    assert abs(d.to_enu(48.137, 10.07, 0.0)[1] - 111.2) < 0.5  # one millidegree of latitude


def test_datum_parse_and_errors():
    assert Datum.parse("42.1, -71.2, 5") == Datum(42.1, -71.2, 5.0)
    with pytest.raises(ValueError, match="LAT,LON"):
        Datum.parse("42.1")
    with pytest.raises(ValueError, match="latitude"):
        Datum(95.0, 0.0)
    with pytest.raises(ValueError, match="finite"):
        Datum(float("nan"), 0.0)


def test_haversine_course_and_distance():
    assert abs(np.degrees(haversine_bearing(0, 0, 1, 0)) - 0.0) < 1e-9
    assert abs(np.degrees(haversine_bearing(0, 0, 0, 1)) - 90.0) < 1e-9
    assert abs(haversine_distance(0, 0, 0, 1) - 111195.0) < 5.0
