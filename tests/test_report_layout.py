"""report.html as a person reads it: the map cut to the route with a locator inset, GNSS outages marked,
horizontal / vertical and lateral / longitudinal errors apart, every figure inside the page."""

import base64
import re
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO

from graphloc.eval.report_figures import PAGE_IN, gnss_outages, route_figure, route_view

CHROMIUM = Path("/usr/bin/chromium")


def test_gnss_outages_are_the_stretches_without_a_fix():
    t = np.round(np.concatenate([np.arange(0, 10.01, 0.2), np.arange(30, 40.01, 0.2)]), 6)
    assert gnss_outages(t, 0.0, 50.0) == [(10.0, 30.0), (40.0, 50.0)]
    assert gnss_outages(t, 0.0, 44.0) == [(10.0, 30.0)]  # 4 s after the last fix: under the 5 s floor
    assert gnss_outages(t, -8.0, 40.0) == [(-8.0, 0.0), (10.0, 30.0)]  # before the first fix too
    assert gnss_outages(None, 0.0, 50.0) == [] and gnss_outages(np.array([]), 0.0, 50.0) == []


def test_the_route_fills_the_map_and_an_inset_shows_where_it_is():
    # a 2 km x 2 km district of 40 m blocks; a 150 m route in one corner of it
    blocks = [np.array([[x, y], [x + 30, y], [x + 30, y + 30], [x, y + 30], [x, y]], float)
              for x in range(0, 2000, 40) for y in range(0, 2000, 40)]
    s = np.linspace(0, 1, 200)
    est = np.column_stack([1800 + 150 * s, 1850 + 20 * np.sin(6 * s), np.zeros_like(s)])
    fig = route_figure(est, 100 + 15 * s, ("ground truth", est + 0.3), blocks)
    ax = fig.axes[0]
    v = route_view([est, est + 0.3])
    assert ax.get_xlim() == pytest.approx((v[0], v[1])) and ax.get_ylim() == pytest.approx((v[2], v[3]))
    assert v[1] - v[0] == pytest.approx(150.3 + 2 * 25.0) and v[0] < 1800 and v[1] > 1950.3  # route + 25 m a side
    assert len(ax.child_axes) == 1  # the locator inset
    assert fig.get_size_inches()[0] <= PAGE_IN + 1e-9
    # a prior no bigger than the route's view: no inset
    fig2 = route_figure(est, 100 + 15 * s, None, blocks[-5:])
    assert len(fig2.axes[0].child_axes) == 0


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """`graphloc optimise --prior --gt` on a 300 m simulated drive with a 100 m GNSS outage."""
    import io

    from rich.console import Console

    from graphloc.config.sim import ImuConfig, RouteConfig, UrbanSimConfig, lidar_preset
    from graphloc.optimise_run import optimise_log
    from graphloc.sim.urban import simulate_urban

    d = tmp_path_factory.mktemp("report")
    cfg = UrbanSimConfig(route=RouteConfig(length=300.0), lidar=lidar_preset("vlp16", columns=450),
                         imu=ImuConfig(rate_hz=100.0), seed=3)
    cfg.gnss.outage_length = 100.0
    simulate_urban(d / "sim", osm=REPO / "data" / "sim" / "bavaria_small.osm", config=cfg)
    q = Console(file=io.StringIO())
    optimise_log(d / "sim" / "bag", d / "run", prior=d / "sim" / "map_published.prior",
                 gt=d / "sim" / "ground_truth.tum", console=q, err_console=q)
    return d / "run" / "report.html"


def test_report_figures_fit_the_page_and_show_what_the_run_went_through(report):
    html = report.read_text()
    widths = [struct.unpack(">II", base64.b64decode(b)[16:24])[0]
              for b in re.findall(r"data:image/png;base64,([A-Za-z0-9+/=]+)", html)]
    assert len(widths) >= 3 and max(widths) <= 900  # the page is 900 px wide
    outage = re.search(r"GNSS outages \([^)]*\): (\d+)-(\d+) s", html)
    assert outage is not None
    a, b = int(outage.group(1)), int(outage.group(2))
    assert 5 <= b - a <= 40  # 100 m without fixes at town speeds
    assert "longitudinal / lateral" in html and "no_orientation_near_keyframe" not in html


@pytest.mark.skipif(not CHROMIUM.exists(), reason="needs Debian's chromium: apt-get install -y chromium")
def test_report_in_headless_chromium_has_no_sideways_scroll(report, tmp_path):
    """The page laid out by a real browser at a laptop's 1000 px: nothing wider than the window."""
    probe = tmp_path / "probe.html"
    script = ("<script>window.addEventListener('load',()=>{const o=document.documentElement.scrollWidth-"
              "window.innerWidth;document.body.setAttribute('data-overflow',String(o));"
              "document.body.setAttribute('data-images',String(document.images.length));});</script>")
    probe.write_text(report.read_text().replace("</body>", script + "</body>"))
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--window-size=1000,900", "--virtual-time-budget=3000"]
    dom = subprocess.run([str(CHROMIUM), *flags, "--dump-dom", probe.as_uri()], capture_output=True, text=True,
                         timeout=120).stdout
    m = re.search(r'data-overflow="(-?\d+)"', dom)
    assert m is not None, dom[:300]
    assert int(m.group(1)) <= 0
    assert int(re.search(r'data-images="(\d+)"', dom).group(1)) >= 3
    shot = tmp_path / "report.png"
    subprocess.run([str(CHROMIUM), *flags, f"--screenshot={shot}", report.as_uri()], capture_output=True, timeout=120)
    assert shot.exists() and shot.stat().st_size > 10_000
