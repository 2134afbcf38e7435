"""LiDAR odometry frontend: KISS-ICP on real scans, and covariance from the registration geometry."""

import numpy as np

from graphloc.config import LidarConfig
from graphloc.frontend.base import FrontendContext
from graphloc.frontend.lidar_odometry import LidarOdometryFrontend
from graphloc.frontend.registration_covariance import point_to_plane_information
from graphloc.types import LidarScan


def _pcd(path):
    b = path.read_bytes()
    i = b.index(b"DATA binary\n") + len(b"DATA binary\n")
    a = np.frombuffer(b[i:], np.float32).reshape(-1, 4)[:, :3].astype(float)
    return a[np.linalg.norm(a, axis=1) > 0.5]  # the files hold invalid returns at range 0


def test_kiss_icp_on_the_fast_gicp_pair(real_data):
    d = real_data / "lidar_scan_pair_fast_gicp"
    ref = np.loadtxt(d / "relative.txt")
    fe = LidarOdometryFrontend(LidarConfig(deskew=False, max_range=80.0), FrontendContext())
    fe.push(LidarScan(t=0.0, points=_pcd(d / "251370668.pcd")))
    fe.push(LidarScan(t=1.0, points=_pcd(d / "251371071.pcd")))
    est = fe.poses[1]
    assert np.linalg.norm(est[:3, 3] - ref[:3, 3]) < 0.08  # the reference is itself a GICP result
    dR = est[:3, :3].T @ ref[:3, :3]
    assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 0.3
    assert fe.accepted == 2


def _corridor(n=4000, length=60.0, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-length / 2, length / 2, n)
    side = rng.choice([-2.0, 2.0], n)
    z = rng.uniform(0.2, 3.0, n)
    walls = np.column_stack([x, side + rng.normal(0, 0.01, n), z])
    floor = np.column_stack([rng.uniform(-length / 2, length / 2, n // 2), rng.uniform(-2, 2, n // 2),
                             rng.normal(0, 0.01, n // 2)])
    return np.vstack([walls, floor])


def test_corridor_is_uncertain_along_its_axis():
    pts = _corridor()
    geo = point_to_plane_information(pts[::3], np.eye(4), pts, k=8, max_distance=2.0)
    sig = np.sqrt(np.diag(geo.covariance()))
    assert geo.n_used > 500
    # tangent [rx, ry, rz, x, y, z]: x is the corridor axis
    assert sig[3] > 8 * sig[4] and sig[3] > 8 * sig[5]
    # close the corridor with an end wall: the axis becomes observable
    rng = np.random.default_rng(1)
    end = np.column_stack([np.full(800, 30.0), rng.uniform(-2, 2, 800), rng.uniform(0.2, 3, 800)])
    box = np.vstack([pts, end])
    sig2 = np.sqrt(np.diag(point_to_plane_information(box[::3], np.eye(4), box, k=8, max_distance=2.0).covariance()))
    assert sig2[3] < 0.25 * sig[3]


def test_bad_scans_are_counted_not_fatal():
    fe = LidarOdometryFrontend(LidarConfig(deskew=False), FrontendContext())
    pts = _corridor(2000)
    pts[:5] = np.nan
    fe.push(LidarScan(t=0.0, points=pts, origin="a"))
    fe.push(LidarScan(t=0.1, points=np.zeros((3, 3)), origin="b"))
    fe.push(LidarScan(t=0.0, points=pts[5:], origin="c"))
    assert fe.rejections["nan_points_dropped"] == 1 and fe.rejections["empty_scan"] == 1
    assert fe.rejections["time_not_increasing"] == 1 and fe.accepted == 1


def test_local_map_thinning_matches_kiss_voxel_down_sample():
    """The covariance map keeps exactly the points KISS-ICP's own voxel_down_sample would keep."""
    from kiss_icp.mapping import VoxelHashMap
    from kiss_icp.voxelization import voxel_down_sample

    from graphloc.frontend.lidar_odometry import first_point_per_voxel

    rng = np.random.default_rng(3)
    for voxel in (1.0, 0.8, 0.25):
        vm = VoxelHashMap(voxel, 100.0, 20)
        for _ in range(5):  # several scans into the same voxels, negative coordinates included
            vm.update(rng.uniform(-30, 30, (20000, 3)) * np.array([1, 1, 0.1]), np.eye(4))
        cloud = vm.point_cloud()
        mine = first_point_per_voxel(cloud, voxel)
        ref = voxel_down_sample(cloud, voxel)
        assert len(cloud) > len(mine)  # voxels hold several points: there is something to thin
        assert len(mine) == len(ref)
        assert {tuple(p) for p in mine.round(12)} == {tuple(p) for p in ref.round(12)}


def test_closed_form_eigenpairs_match_lapack():
    """The covariance's plane normals: closed form against numpy's eigh on planes, lines, blobs, 2D and 3D."""
    from graphloc.frontend.registration_covariance import smallest_eigenpairs

    rng = np.random.default_rng(7)
    for dims in (2, 3):
        scales = rng.uniform(1e-4, 3.0, (4000, dims))
        scales[:1000, 0] = 1e-5  # flat (plane / line) neighbourhoods, as on walls
        Q, _ = np.linalg.qr(rng.normal(size=(4000, dims, dims)))
        A = Q @ (scales[:, :, None] * np.eye(dims)) @ Q.transpose(0, 2, 1)
        w, v = np.linalg.eigh(A)
        w0, w1, n = smallest_eigenpairs(A)
        assert np.allclose(w0, w[:, 0], atol=1e-9 * w[:, -1].max()) and np.allclose(w1, w[:, 1], atol=1e-9 * w[:, -1].max())
        gap = (w[:, 1] - w[:, 0]) / w[:, -1]
        ok = gap > 1e-3  # where the smallest eigenvalue is distinct, its eigenvector is defined
        assert np.all(np.abs(np.einsum("ni,ni->n", n[ok], v[ok, :, 0])) > 1 - 1e-6)
        assert np.allclose(np.linalg.norm(n, axis=1), 1.0)


def test_kiss_icp_deskews_to_the_end_of_the_sweep():
    """What the keyframe time rests on: KISS-ICP 1.3 moves every point into the sensor frame of the sweep's last
    point (normalised time 1), so its registered pose is the pose at that time."""
    from kiss_icp.config import load_config
    from kiss_icp.preprocess import get_preprocessor

    kc = load_config(None)
    kc.data.deskew, kc.data.max_range, kc.data.min_range = True, 100.0, 0.0
    pts = np.array([[5.0, 0, 0], [0, 7.0, 0], [-9.0, 0, 0]])
    delta = np.eye(4)
    delta[0, 3] = 1.0  # the sensor moves 1 m forward over the sweep
    out = np.asarray(get_preprocessor(kc).preprocess(pts, np.array([0.0, 0.5, 1.0]), delta))
    assert np.allclose(out, pts - np.array([[1.0, 0, 0], [0.5, 0, 0], [0.0, 0, 0]]))
    fe = LidarOdometryFrontend(LidarConfig(), FrontendContext())
    scan = LidarScan(t=10.0, points=pts, point_times=np.array([10.0, 10.05, 10.1]))
    assert fe._pose_time(scan) == 10.1
