"""Loop closure on a real log (ACES, CARMEN 2D laser): closures found, verified, gated; wrong ones change nothing."""

import bz2
import dataclasses

import gtsam
import numpy as np
import pytest
from conftest import BUNDLED

from graphloc.config import load_config
from graphloc.core.rejections import Rejections
from graphloc.eval.evaluate import evaluate_relations
from graphloc.graph.pose_graph import PoseGraph, X
from graphloc.graph.smoother import BatchSmoother
from graphloc.io.source import open_source
from graphloc.loops import Closure, close_loops, gate_and_add, keyframe_scans
from graphloc.pipeline import OfflinePipeline

CFG = BUNDLED / "configs" / "carmen_2d.yaml"


def _cfg(enabled: bool):
    cfg = load_config(CFG)
    return cfg.model_copy(update={"loops": cfg.loops.model_copy(update={"enabled": enabled})})


def _copy(pg: PoseGraph) -> PoseGraph:
    return PoseGraph(gtsam.NonlinearFactorGraph(pg.graph), pg.values, pg.times, list(pg.tags), list(pg.meta))


def _positions(values: gtsam.Values, n: int) -> np.ndarray:
    return np.stack([values.atPose3(X(i)).translation() for i in range(n)])


@pytest.fixture(scope="module", autouse=True)
def one_set_of_place_recognition_candidates():
    """map-closures seeds its RANSAC from std::random_device, so two calls on one estimate may propose different
    candidates (docs/architecture.md). The comparisons here are between runs that differ in one injected candidate
    or closure: every run in this module takes the candidates the first call proposed, so that one difference is
    all that differs."""
    import copy

    import graphloc.loops.closer as closer

    first = {}
    real = closer.place_recognition

    def once(scans, poses, *args, **kw):
        key = (len(scans.points), np.asarray(poses).tobytes())  # one estimate of one log: its first answer
        if key not in first:
            first[key] = real(scans, poses, *args, **kw)
        return copy.deepcopy(first[key])

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(closer, "place_recognition", once)
        yield


@pytest.fixture(scope="module")
def aces(real_data):
    """The whole ACES log without loop closing: the estimate loops are closed on."""
    log = real_data / "radish_2d_laser" / "aces.clf.bz2"
    cfg = _cfg(False)
    res = OfflinePipeline(cfg, ["lidar", "odom"]).run(open_source(log, **cfg.input.options).read_all())
    assert res.loops is None and "loop" not in res.graph.count_by_tag()
    scans = keyframe_scans(res.frontends.values(), res.values)
    cov = BatchSmoother.pose_covariances(res.graph, res.values)
    return load_config(CFG), res, scans, cov


@pytest.fixture(scope="module")
def closed(aces):
    """Loops closed on that estimate (the default ``loops`` settings)."""
    return _close(aces)


def _close(aces, injected=()):
    cfg, res, scans, cov = aces
    pg = _copy(res.graph)
    sm = BatchSmoother(cfg.smoother.max_iterations, cfg.smoother.relative_error_tol)
    return pg, close_loops(cfg, pg, res.values, scans, sm, cov, injected)


def test_aces_closes_loops_and_improves_the_relations(aces, closed, real_data):
    cfg, res, scans, _ = aces
    assert scans.planar and len(scans.points) == len(res.graph)
    pg, out = closed
    s = out.summary()
    # measured: 26 local maps, 24 place-recognition and 24 distance candidates, 20 accepted, 5 removed by the gate
    assert s["local_maps"] == 26
    assert s["candidates"]["place_recognition"] >= 15
    assert 15 <= s["accepted"] <= s["verified"]
    assert s["rejected"].get("low_overlap", 0) >= 10  # most wrong place-recognition guesses fail the overlap test
    assert pg.count_by_tag()["loop"] == s["accepted"]
    rel = real_data / "radish_2d_laser" / "aces.relations"
    before = evaluate_relations(res.dense_trajectory(), rel)["translation_abs"]["mean"]
    after = evaluate_relations(dataclasses.replace(res, values=out.values).dense_trajectory(), rel)
    after = after["translation_abs"]["mean"]
    # measured: 0.095 m without closures, 0.061 m with
    assert before > 0.09
    assert after < 0.07


def test_wrong_candidate_is_rejected_and_changes_nothing(aces, closed):
    cfg, res, scans, _ = aces
    _, ref = closed
    # keyframes 100 and 700 are in different corridors; the guess says they are the same place
    _, out = _close(aces, injected=[(100, 700, np.eye(4))])
    assert out.candidates["injected"] == 1
    assert out.outcome(100, 700) in {"low_overlap", "not_converged", "high_residual"}
    assert out.rejections[out.outcome(100, 700)] == ref.rejections[out.outcome(100, 700)] + 1
    n = len(res.graph)
    moved = np.linalg.norm(_positions(out.values, n) - _positions(ref.values, n), axis=1).max()
    assert moved <= 0.01


def test_gate_removes_a_wrong_closure_that_passed_registration(aces, closed):
    """A closure with a tight covariance and a 3 m error (as an aliased corridor would give), added with the
    verified ones, is removed by the chi-square gate: the map with it equals the map without it."""
    cfg, res, scans, _ = aces
    sm = BatchSmoother(cfg.smoother.max_iterations, cfg.smoother.relative_error_tol)
    _, ok = closed
    good = [Closure(c.ref, c.query, c.ref_T_query, c.covariance) for c in ok.accepted]
    est = np.linalg.inv(res.values.atPose3(X(200)).matrix()) @ res.values.atPose3(X(650)).matrix()
    wrong_T = est.copy()
    wrong_T[:2, 3] += [3.0, 0.0]
    wrong = Closure(200, 650, wrong_T, np.diag([1e-4] * 3 + [1e-4] * 3))
    pg = _copy(res.graph)
    rej = Rejections()
    closures = good + [wrong]
    out = gate_and_add(pg, res.values, closures, cfg, sm, True, rej)
    assert closures[-1].status == "inconsistent_with_graph"
    assert rej["inconsistent_with_graph"] >= 1
    assert pg.count_by_tag()["loop"] == sum(c.status == "accepted" for c in closures)
    n = len(res.graph)
    moved = np.linalg.norm(_positions(out.values, n) - _positions(ok.values, n), axis=1).max()
    assert moved <= 0.01
    # alone it would pass: one closure has nothing in the graph to disagree with (measured chi2 0.01), which is
    # why verification, not the gate, is the first line (test_wrong_candidate_is_rejected_and_changes_nothing)


def test_loops_disabled_gives_the_old_result(real_data, tmp_path):
    src = real_data / "radish_2d_laser" / "aces.clf.bz2"
    with bz2.open(src, "rt") as fh:
        lines = [next(fh) for _ in range(1500)]
    log = tmp_path / "aces_head.clf"
    log.write_text("".join(lines))
    runs = {}
    for enabled in (True, False):
        cfg = _cfg(enabled)
        runs[enabled] = OfflinePipeline(cfg, ["lidar", "odom"]).run(open_source(log, **cfg.input.options).read_all())
    on, off = runs[True], runs[False]
    assert off.loops is None and "loops" not in off.summary() and "loops" not in off.rejected()
    assert on.loops is not None and "loops" in on.summary()
    # no revisit in the first 1500 lines: nothing accepted, and the estimate is the old one (to 1e-9: KISS-ICP's
    # threads make two runs of one config differ in the last digits, tests/test_run_outputs.py)
    assert on.loops["accepted"] == 0
    assert np.abs(on.trajectory.positions - off.trajectory.positions).max() < 1e-9


def test_config_section_is_validated():
    from graphloc.config import GraphlocConfig

    assert GraphlocConfig().loops.enabled
    with pytest.raises(ValueError):
        GraphlocConfig(loops={"overlap_threshold": 1.5})
    with pytest.raises(ValueError):
        GraphlocConfig(loops={"no_such_field": 1})
