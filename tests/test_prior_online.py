"""`graphloc-prior ingest --bbox / --place` end to end, against a local HTTP server on 127.0.0.1.

The server answers as Overpass and Nominatim do (the interpreter's JSON, Nominatim's search JSON).
Its Overpass response is the bundled Bavaria OSM XML turned into Overpass JSON here with
ElementTree, independently of osmnx. So the online prior must be
the file's prior, edge for edge. No test here touches the network.
"""

from __future__ import annotations

import json
import threading
import urllib.parse
import xml.etree.ElementTree as ET
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from priors.cli import app
from priors.prior_file import read_prior

BAVARIA = Path(__file__).resolve().parents[1] / "data" / "osm" / "planet_10.068,48.135_10.071,48.137.osm"
S, W, N, E = 48.135, 10.068, 48.137, 10.071
DATUM = "48.136,10.0695,500"
runner = CliRunner()

def overpass_json(path: Path) -> dict:
    """The answer Overpass gives for every element of an OSM XML file (`[out:json]`: nodes, ways, relations)."""
    elements = []
    for el in ET.parse(path).getroot():
        if el.tag not in ("node", "way", "relation"):  # <bounds>, <meta>
            continue
        tags = {t.get("k"): t.get("v") for t in el.findall("tag")}
        base = {"type": el.tag, "id": int(el.get("id"))}
        if el.tag == "node":
            base.update(lat=float(el.get("lat")), lon=float(el.get("lon")))
        elif el.tag == "way":
            base["nodes"] = [int(nd.get("ref")) for nd in el.findall("nd")]
        elif el.tag == "relation":
            base["members"] = [{"type": m.get("type"), "ref": int(m.get("ref")), "role": m.get("role")}
                               for m in el.findall("member")]
        if tags:
            base["tags"] = tags
        elements.append(base)
    return {"version": 0.6, "generator": "stored response", "elements": elements}


class _Handler(BaseHTTPRequestHandler):
    def log_message(self, *args) -> None:  # quiet
        pass

    def _send(self, body: bytes, ctype: str) -> None:
        self.send_response(200)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def do_GET(self) -> None:  # noqa: N802 (http.server's name)
        url = urllib.parse.urlparse(self.path)
        self.server.calls.append(("GET", url.path, urllib.parse.parse_qs(url.query)))
        if url.path == "/search":
            ring = [[W, S], [E, S], [E, N], [W, N], [W, S]]
            hit = {"place_id": 1, "osm_type": "relation", "osm_id": 42, "lat": str((S + N) / 2), "lon": str((W + E) / 2),
                   "boundingbox": [str(S), str(N), str(W), str(E)], "display_name": "Testdorf, Bayern",
                   "class": "boundary", "type": "administrative", "importance": 0.5,
                   "geojson": {"type": "Polygon", "coordinates": [ring]}}
            self._send(json.dumps([hit]).encode(), "application/json")
        else:
            self.send_error(404)

    def do_POST(self) -> None:  # noqa: N802
        data = self.rfile.read(int(self.headers.get("Content-Length", 0))).decode()
        self.server.calls.append(("POST", self.path, urllib.parse.parse_qs(data)))
        if self.path == "/api/interpreter":
            self._send(json.dumps(self.server.response).encode(), "application/json")
        else:
            self.send_error(404)


@pytest.fixture()
def server():
    srv = ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    srv.calls, srv.response = [], overpass_json(BAVARIA)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    yield srv
    srv.shutdown()
    srv.server_close()


def _edges(path: Path) -> np.ndarray:
    e = np.round(np.asarray(read_prior(path).edges, dtype=float), 6)
    return e[np.lexsort(e.T[::-1])]


def _ingest(*args: str):
    return runner.invoke(app, ["ingest", *args, "--datum", DATUM])


@pytest.fixture(scope="module")
def file_prior(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("file") / "file.prior"
    r = _ingest(str(BAVARIA), "-o", str(out))
    assert r.exit_code == 0, r.output
    return out


def test_bbox_through_a_local_overpass_gives_the_file_prior_and_caches_it(server, file_prior, tmp_path):
    url = f"http://127.0.0.1:{server.server_port}/api"
    out, cache = tmp_path / "online.prior", tmp_path / "cache"
    r = _ingest("--bbox", f"{S},{W},{N},{E}", "--overpass-url", url, "--cache-dir", str(cache), "-o", str(out))
    assert r.exit_code == 0, r.output
    posts = [c for c in server.calls if c[0] == "POST"]
    assert len(posts) == 1 and posts[0][1] == "/api/interpreter"
    query = posts[0][2]["data"][0]
    assert "node['building'](poly:'48.135000 10.068000 48.135000 10.071000" in query  # the bbox's ring, lat lon
    assert not [c for c in server.calls if c[1] == "/api/status"]  # a named server is not asked for slots
    a, b = _edges(file_prior), _edges(out)
    assert a.shape == b.shape and a.shape[0] > 100
    assert np.abs(a - b).max() < 1e-6
    online, offline = read_prior(out), read_prior(file_prior)
    assert online.counts() == offline.counts() and sorted(online.osm_id) == sorted(offline.osm_id)
    assert f"overpass:bbox={S},{W},{N},{E}" in json.dumps(online.provenance)

    # the same query again, with the server gone (the port refuses): answered from osmnx's cache, same prior
    server.shutdown()
    server.server_close()
    again = tmp_path / "again.prior"
    r2 = _ingest("--bbox", f"{S},{W},{N},{E}", "--overpass-url", url, "--cache-dir", str(cache), "-o", str(again))
    assert r2.exit_code == 0, r2.output
    assert np.array_equal(_edges(again), b)

    # a new cache and no server: one clear line, no traceback, no file
    lost = tmp_path / "lost.prior"
    r3 = _ingest("--bbox", f"{S},{W},{N},{E}", "--overpass-url", url, "--cache-dir", str(tmp_path / "c2"), "-o", str(lost))
    assert r3.exit_code == 1 and "cannot reach" in r3.output and "Traceback" not in r3.output
    assert not lost.exists()


def test_place_through_local_nominatim_and_overpass(server, file_prior, tmp_path):
    base = f"http://127.0.0.1:{server.server_port}"
    out = tmp_path / "place.prior"
    r = _ingest("--place", "Testdorf", "--overpass-url", f"{base}/api", "--nominatim-url", base,
                "--cache-dir", str(tmp_path / "cache"), "-o", str(out))
    assert r.exit_code == 0, r.output
    searches = [c for c in server.calls if c[1] == "/search"]
    assert len(searches) == 1 and searches[0][2]["q"] == ["Testdorf"]
    assert np.abs(_edges(file_prior) - _edges(out)).max() < 1e-6


def test_the_default_endpoint_is_put_back(server, tmp_path):
    import osmnx as ox

    before = (ox.settings.overpass_url, ox.settings.overpass_rate_limit)
    r = _ingest("--bbox", f"{S},{W},{N},{E}", "--overpass-url", f"http://127.0.0.1:{server.server_port}/api",
                "--cache-dir", str(tmp_path / "cache"), "-o", str(tmp_path / "p.prior"))
    assert r.exit_code == 0, r.output
    assert (ox.settings.overpass_url, ox.settings.overpass_rate_limit) == before
