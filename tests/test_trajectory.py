"""Trajectory readers, interpolation, time checks and the quasi-rigorous geometry (docs/conventions.md Section 1)."""
import numpy as np
import pyproj
import pytest

from lidarcal.errors import InputError, TimeSpanError
from lidarcal.io.control import read_control, write_control
from lidarcal.io.las import read_las
from lidarcal.trajectory import (Trajectory, point_geometry, read_sbet_records, read_trajectory,
                                 strip_geometry, write_sbet, write_trajectory_csv)


def test_proj_transform_works_in_venv():
    tr = pyproj.Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    x, y, z = tr.transform(0.0, 0.0, 0.0)
    assert abs(x - 6378137.0) < 1e-6 and abs(y) < 1e-6 and abs(z) < 1e-6
    utm = pyproj.Transformer.from_crs("EPSG:4326", "EPSG:32611", always_xy=True)
    e, n = utm.transform(-117.0, 0.0)
    assert abs(e - 500000.0) < 1e-6


def test_titan_scan_angle_recovered(real_data):
    s = read_las(real_data / "ncalm-titan/112-one-scan-cycle.laz")
    tr = read_trajectory(real_data / "ncalm-titan/112-trajectory.txt", crs=s.crs)
    assert tr.roll is None and tr.pitch is not None and tr.heading is not None
    g = strip_geometry(s, tr)
    # Habib's beta is positive to the left of the flight (docs/conventions.md Section 1), LAS scan angles to the right
    r = np.corrcoef(np.degrees(g.beta), -s.scan_angle_deg)[0, 1]
    assert r >= 0.99
    assert 540 < g.range.min() and g.range.max() < 620
    # heading: flying west (azimuth ~ -90 deg), so k = atan2(-dX, dY) ~ +90 deg
    assert abs(np.degrees(np.median(g.k)) - 90.0) < 2.0


def test_leeward_sbet_scan_angle_recovered(real_data):
    s = read_las(real_data / "leeward/points.las")
    assert s.crs is None
    with pytest.raises(InputError, match="CRS"):
        read_trajectory(real_data / "leeward/sbet.out")
    tr = read_trajectory(real_data / "leeward/sbet.out", crs="EPSG:32611")
    assert tr.time.size == 200 and tr.time_system == "week"
    g = strip_geometry(s, tr)
    assert np.corrcoef(np.degrees(g.beta), -s.scan_angle_deg)[0, 1] >= 0.99
    assert 4400 < g.range.min() and g.range.max() < 5400
    # scan angle magnitudes agree to about a degree (LAS stores whole degrees)
    assert np.median(np.abs(np.degrees(g.beta) + s.scan_angle_deg)) < 1.5


def _line(n=201, heading_deg=30.0, speed=60.0, h=1000.0):
    t = np.linspace(1000.0, 1010.0, n)
    a = np.radians(heading_deg)
    d = np.array([np.sin(a), np.cos(a), 0.0])  # azimuth clockwise from north
    xyz = np.array([500000.0, 5000000.0, h]) + (t - t[0])[:, None] * speed * d
    return Trajectory(time=t, xyz=xyz, heading=np.full(n, a), roll=np.zeros(n), pitch=np.zeros(n),
                      time_system="adjusted")


def test_geometry_closed_form():
    tr = _line()
    t = np.array([1002.0, 1005.0, 1007.5])
    fire = tr.position(t)
    a = np.radians(30.0)
    right = np.array([np.cos(a), -np.sin(a), 0.0])  # right of an azimuth-30 track
    x_true = np.array([-300.0, 0.0, 250.0])
    pts = fire + x_true[:, None] * right + np.array([0, 0, -1000.0])
    g = point_geometry(pts, t, tr)
    np.testing.assert_allclose(g.x, x_true, atol=1e-6)
    np.testing.assert_allclose(g.z, -1000.0, atol=1e-9)
    np.testing.assert_allclose(g.k, -a, atol=1e-9)  # counter-clockwise from grid Y
    np.testing.assert_allclose(g.beta, np.arctan(x_true / -1000.0), atol=1e-9)
    np.testing.assert_allclose(g.range, np.hypot(x_true, 1000.0), atol=1e-6)


def test_attitude_interpolation_wraps():
    t = np.array([0.0, 1.0, 2.0])
    tr = Trajectory(time=t, xyz=np.zeros((3, 3)) + [[0, 0, 0], [1, 0, 0], [2, 0, 0]],
                    heading=np.radians([179.0, -179.0, -177.0]), time_system="week")
    _, _, h = tr.attitude([0.5, 1.5])
    np.testing.assert_allclose(np.cos(h - np.radians([180.0, -178.0])), 1.0, atol=1e-12)


def test_time_checks():
    tr = _line()
    with pytest.raises(TimeSpanError, match=r"1000\.000-1010\.000"):
        tr.check_covers(np.array([5.0, 6.0]))
    with pytest.raises(TimeSpanError, match="outside"):
        tr.check_covers(np.array([1005.0, 1020.0]))
    with pytest.raises(TimeSpanError, match="time systems differ"):
        tr.check_covers(np.array([1005.0]), time_system="week")
    gap = Trajectory(time=np.r_[np.arange(0, 10, 0.01), np.arange(20, 30, 0.01)],
                     xyz=np.zeros((2000, 3)) + np.arange(2000)[:, None], time_system="week")
    with pytest.raises(TimeSpanError, match="gap"):
        gap.check_covers(np.array([5.0, 15.0]))
    gap.check_covers(np.array([5.0, 25.0]))


def test_sbet_and_csv_round_trip(tmp_path):
    tr = _line(heading_deg=-100.0)
    geo = pyproj.Transformer.from_crs("EPSG:32610", "EPSG:4979", always_xy=True)
    lon, lat, h = geo.transform(tr.xyz[:, 0], tr.xyz[:, 1], tr.xyz[:, 2])
    p = write_sbet(tmp_path / "t.sbet", tr.time, np.radians(lat), np.radians(lon), h,
                   tr.roll, tr.pitch, tr.heading)
    assert p.stat().st_size == tr.time.size * 17 * 8
    assert read_sbet_records(p).size == tr.time.size
    back = read_trajectory(p, crs="EPSG:32610")
    np.testing.assert_allclose(back.xyz, tr.xyz, atol=1e-6)
    np.testing.assert_allclose(back.heading, tr.heading, atol=1e-12)
    assert back.convergence is not None and np.all(np.abs(back.convergence) < 0.05)
    c = write_trajectory_csv(tmp_path / "t.csv", back)
    again = read_trajectory(c, crs="EPSG:32610")
    np.testing.assert_allclose(again.xyz, tr.xyz, atol=1e-3)
    np.testing.assert_allclose(again.heading, tr.heading, atol=1e-8)


def test_text_trajectory_errors(tmp_path):
    f = tmp_path / "t.txt"
    f.write_text("a,b\n1,2\n3,4\n")
    with pytest.raises(InputError, match="time column"):
        read_trajectory(f)
    f.write_text("time;X;Y;Z\n1;0;0;0\n2;1;x;0\n")
    with pytest.raises(InputError, match="not numeric"):
        read_trajectory(f)
    f.write_bytes(b"\x00\x01" * 5)
    with pytest.raises(InputError, match="SBET"):
        read_trajectory(f)


@pytest.mark.parametrize("sep, fmt", [(",", "%.6f"), (";", "%.9g"), ("\t", "%r"), (" ", "%r"), ("  ", "%.4e")])
def test_text_trajectory_numbers_are_pythons_floats(tmp_path, sep, fmt):
    """numpy's parser reads the same doubles as ``float()`` (the rows as written, any notation)."""
    rng = np.random.default_rng(len(fmt))
    n = 3000
    t = 306600000.0 + np.arange(n) * 0.005
    vals = np.column_stack([t, rng.normal(5e5, 1e3, n), rng.normal(5.4e6, 1e3, n), rng.normal(1e3, 10, n),
                            rng.normal(0, 1e-3, n) * 10.0 ** rng.integers(-6, 3, n)])
    rows = [sep.join(["%.6f" % r[0]] + [fmt % v for v in r[1:]]) for r in vals]
    f = tmp_path / "t.txt"
    f.write_text(sep.join(["GpsTime", "X", "Y", "Z", "Roll"]) + "\n" + "\n".join(rows) + "\n")
    tr = read_trajectory(f, crs="EPSG:32611")
    want = np.array([[float(s) for s in (r.split() if sep.strip() == "" else r.split(sep))] for r in rows])
    np.testing.assert_array_equal(tr.time, want[:, 0])
    np.testing.assert_array_equal(tr.xyz, want[:, 1:4])
    np.testing.assert_array_equal(tr.roll, np.radians(want[:, 4]))


def test_text_trajectory_quoted_and_short_rows(tmp_path):
    f = tmp_path / "t.csv"
    f.write_text('time,X,Y,Z\n"1.0","2",3,4\n2,3,4,5\n3,4,5,6\n')      # quotes: through csv
    tr = read_trajectory(f, crs="EPSG:32611")
    assert tr.time.tolist() == [1.0, 2.0, 3.0] and tr.xyz[0].tolist() == [2.0, 3.0, 4.0]
    f.write_text("time,X,Y,Z\n1,2,3,4\n2,3,4\n3,4,5,6\n")
    with pytest.raises(InputError):
        read_trajectory(f, crs="EPSG:32611")


def test_control_points(tmp_path):
    f = tmp_path / "c.csv"
    f.write_text("id,x,y,z\nA,1,2,3\nB,4,5,\n")
    cp = read_control(f)
    assert list(cp.ids) == ["A", "B"]
    assert cp.has_z.tolist() == [True, False] and cp.has_xy.all()
    f2 = tmp_path / "v.csv"
    f2.write_text("ID X Y\nP1 10 20\n")
    cp2 = read_control(f2)
    assert not cp2.has_z.any()
    out = write_control(tmp_path / "w.csv", cp.ids, cp.xyz)
    assert read_control(out).xyz[1, 2] != read_control(out).xyz[1, 2]  # NaN survives
    f3 = tmp_path / "bad.csv"
    f3.write_text("id,x,y,z\nA,1,zz,3\n")
    with pytest.raises(InputError, match="line 2"):
        read_control(f3)


def _reference_geometry(xyz, t, tr, dt=0.5):
    """point_geometry as written before the fast paths (the per-point formulas of
    docs/conventions.md Section 1), to check that those paths give the same numbers bit for bit."""
    T = tr.time
    i = np.clip(np.searchsorted(T, t, side="right") - 1, 0, T.size - 2)
    w = np.clip((t - T[i]) / (T[i + 1] - T[i]), 0.0, 1.0)
    firing = tr.xyz[i]
    firing += w[:, None] * (tr.xyz[i + 1] - firing)
    _, vel_s = tr._sample_lines(dt)
    k = (np.interp(t, T, np.unwrap(np.arctan2(-vel_s[:, 0], vel_s[:, 1]))) + np.pi) % (2 * np.pi) - np.pi
    d = xyz - firing
    c, s = np.cos(k), np.sin(k)
    x = d[:, 0] * c + d[:, 1] * s
    z = d[:, 2]
    beta = np.arctan(x / np.where(z == 0, -1e-9, z))
    return firing, k, x, z, beta, np.sqrt(np.einsum("ij,ij->i", d, d))


def test_fast_interpolation_is_bit_identical():
    """The sorted-time bracket, np.take gathers, cached steps and the partial remainder of
    _wrap give exactly the numbers of the per-point formulas (time order, shuffled, repeated
    times, times on samples and beyond the ends; headings across +-pi); so does correction
    with the cached cos k, sin k against the formula of Habib Eq. 8."""
    from lidarcal.biasmodel import correction, design_matrix

    rng = np.random.default_rng(3)
    T = 1000.0 + np.cumsum(rng.uniform(0.004, 0.006, 3000))
    ang = np.linspace(0.0, 6 * np.pi, T.size)              # circles: headings cross +-pi
    xyz_t = np.column_stack([500.0 * np.cos(ang) + 3e5, 500.0 * np.sin(ang) + 5e6, 1000.0 + ang])
    tr = Trajectory(time=T, xyz=xyz_t, time_system="week")
    t = np.sort(np.r_[rng.uniform(T[0] - 0.002, T[-1] + 0.002, 20_000), T[100:110], T[100:110]])
    for times in (t, rng.permutation(t)):
        pts = np.column_stack([rng.uniform(2.9e5, 3.1e5, times.size), rng.uniform(4.9e6, 5.1e6, times.size),
                               rng.uniform(0, 200, times.size)])
        g = point_geometry(pts, times, tr, check=False)
        ref = _reference_geometry(pts, times, tr)
        for a, b in zip((g.firing, g.k, g.x, g.z, g.beta, g.range), ref):
            assert np.array_equal(a, b)
        delta = np.array([0.05, -0.03, 0.08, 1e-4, -2e-4, 1.5e-4, 0.02, 1e-4])
        A = design_matrix(g.x, g.z, g.k, g.beta)
        c_ref = np.einsum("nij,j->ni", A, delta)
        got = correction(g, delta)
        np.testing.assert_allclose(got, c_ref, rtol=0, atol=1e-12)
        k, x, z, beta = g.k, g.x, g.z, g.beta
        dX, dY, dZ, dw, dphi, dk, dr, dS = delta
        lat = dX + z * dphi - np.sin(beta) * dr + z * beta * dS
        along = dY - z * dw + x * dk
        up = dZ - x * dphi - np.cos(beta) * dr - x * beta * dS
        c, s = np.cos(k), np.sin(k)
        assert np.array_equal(got, np.column_stack([c * lat - s * along, s * lat + c * along, up]))
        assert np.array_equal(correction(g.subset(slice(None)), delta), got)   # recomputed cos, sin
    # _wrap's remainder only where needed, NaN and the ends included
    from lidarcal.trajectory import _wrap

    a = np.r_[rng.uniform(-20, 20, 10_000), -np.pi, np.pi, 0.0, -0.0, np.nan, np.inf, 3 * np.pi]
    with np.errstate(invalid="ignore"):          # inf % 2 pi is NaN, with numpy's warning
        assert np.array_equal(_wrap(a), (a + np.pi) % (2 * np.pi) - np.pi, equal_nan=True)


def test_gap_check_only_looks_at_gaps_within_the_times():
    gap = Trajectory(time=np.r_[np.arange(0, 10, 0.01), np.arange(20, 30, 0.01), np.arange(40, 50, 0.01)],
                     xyz=np.zeros((3000, 3)) + np.arange(3000)[:, None], time_system="week")
    gap.check_covers(np.array([21.0, 25.0]))
    with pytest.raises(TimeSpanError, match=r"2 points fall in trajectory gaps \(the first from 29\.990"):
        gap.check_covers(np.array([25.0, 35.0, 45.0, 36.0]))
    with pytest.raises(TimeSpanError, match="gap"):
        gap.check_covers(np.array([np.nan, 15.0, 5.0]))


def test_sample_interval_and_gaps_follow_a_new_time_array():
    """They are kept per time array (a streamed product checks every chunk): a new array counts."""
    from lidarcal.errors import TimeSpanError
    from lidarcal.trajectory import Trajectory

    t = 100.0 + np.arange(2000) * 0.01
    tr = Trajectory(time=t, xyz=np.column_stack([np.arange(2000.0), np.zeros(2000), np.full(2000, 500.0)]))
    assert tr.sample_interval == pytest.approx(0.01)
    tr.check_covers(np.array([105.005]))
    t2 = t.copy()
    t2[1000:] += 5.0                                    # a 5 s gap from 109.99 s
    tr.time = t2
    assert tr.sample_interval == pytest.approx(0.01)
    with pytest.raises(TimeSpanError, match="gaps"):
        tr.check_covers(np.array([112.0]))
    tr.time = t * 2.0 - 100.0                            # every step 0.02 s, no gap
    assert tr.sample_interval == pytest.approx(0.02)
    tr.check_covers(np.array([112.0]))
