"""Readers: every shared scan, one small generated file per format, broken files."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.io import PointCloud, PointCloudError, read_points, sniff_format
from tests.paths import EXAMPLE, SCANS

SCAN_FILES = sorted(p for p in SCANS.iterdir() if p.is_file())


@pytest.fixture
def cloud() -> np.ndarray:
    return np.random.default_rng(0).uniform(-1, 1, (200, 3))


@pytest.mark.parametrize("path", SCAN_FILES + [EXAMPLE], ids=lambda p: p.name)
def test_reads_every_shared_scan(path):
    pc = read_points(path)
    assert pc.points.shape[1] == 3 and len(pc.points) > 100
    assert np.isfinite(pc.points).all()
    assert pc.n_read == len(pc.points) + pc.n_nonfinite + pc.n_duplicates
    assert len(np.unique(pc.points, axis=0)) == len(pc.points)
    assert pc.source == path.name


def test_utm_offset_keeps_precision():
    pc = read_points(SCANS / "pcldata_isprs_samp21-utm.pcd")
    assert pc.offset[1] > 5e6  # a northing: the offset carries it
    assert np.abs(pc.points).max() < 1e4  # points stay small relative to it


def test_las_matches_laspy():
    import laspy

    las = laspy.read(SCANS / "laspy_simple.las")
    pc = read_points(SCANS / "laspy_simple.las")
    ref = np.stack([las.x, las.y, las.z], axis=1)
    ref = np.unique(ref, axis=0)
    got = np.unique(pc.points + pc.offset, axis=0)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-6)


def _check(pc: PointCloud, ref: np.ndarray, fmt: str, atol: float = 1e-6) -> None:
    assert pc.format == fmt
    np.testing.assert_allclose(pc.points + pc.offset, ref, atol=atol)


def test_xyz_txt_csv(tmp_path, cloud):
    np.savetxt(tmp_path / "a.xyz", cloud)
    _check(read_points(tmp_path / "a.xyz"), cloud, "xyz")
    np.savetxt(tmp_path / "a.csv", cloud, delimiter=",", header="x,y,z", comments="")
    _check(read_points(tmp_path / "a.csv"), cloud, "xyz")
    with_extra = np.hstack([cloud, np.ones((len(cloud), 2))])
    np.savetxt(tmp_path / "a.txt", with_extra, header="exported", comments="# ")
    _check(read_points(tmp_path / "a.txt"), cloud, "xyz")


def test_ragged_text_is_refused(tmp_path):
    (tmp_path / "r.xyz").write_text("1 2 3\n4 5 6\n7 8\n")
    with pytest.raises(PointCloudError, match="r.xyz"):
        read_points(tmp_path / "r.xyz")


def test_npy_plain_and_structured(tmp_path, cloud):
    np.save(tmp_path / "a.npy", cloud.astype(np.float32))
    _check(read_points(tmp_path / "a.npy"), cloud, "npy", atol=1e-6)
    rec = np.zeros(len(cloud), dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("i", "u2")])
    rec["x"], rec["y"], rec["z"] = cloud.T
    np.save(tmp_path / "b.npy", rec)
    _check(read_points(tmp_path / "b.npy"), cloud, "npy")


def test_ply_binary_and_ascii(tmp_path, cloud):
    import trimesh

    pc = trimesh.PointCloud(cloud)
    (tmp_path / "b.ply").write_bytes(pc.export(file_type="ply", encoding="binary"))
    _check(read_points(tmp_path / "b.ply"), cloud, "ply", atol=1e-6)
    (tmp_path / "a.ply").write_bytes(pc.export(file_type="ply", encoding="ascii"))
    _check(read_points(tmp_path / "a.ply"), cloud, "ply", atol=1e-6)


@pytest.mark.parametrize("encoding", ["ASCII", "BINARY", "BINARY_COMPRESSED"])
def test_pcd_encodings(tmp_path, cloud, encoding):
    import pypcd4

    pc = pypcd4.PointCloud.from_xyz_points(cloud.astype(np.float32))
    pc.save(tmp_path / "a.pcd", encoding=getattr(pypcd4.Encoding, encoding))
    _check(read_points(tmp_path / "a.pcd"), cloud, "pcd", atol=1e-6)


def test_las_and_laz_round_trip(tmp_path, cloud):
    import laspy

    utm = cloud * 10 + np.array([512_345.0, 5_403_210.0, 250.0])
    for name in ("a.las", "a.laz"):
        las = laspy.create(point_format=3, file_version="1.2")
        las.header.offsets = utm.min(axis=0)
        las.header.scales = [0.001] * 3
        las.x, las.y, las.z = utm.T
        las.write(tmp_path / name)
        pc = read_points(tmp_path / name)
        _check(pc, utm, name[-3:], atol=1e-3)  # the LAS scale is 1 mm
        assert pc.offset[1] > 5e6


def test_truncated_las_is_refused(tmp_path, cloud):
    import laspy

    las = laspy.create(point_format=3, file_version="1.2")
    las.x, las.y, las.z = (cloud * 100).T
    las.write(tmp_path / "t.las")
    data = (tmp_path / "t.las").read_bytes()
    (tmp_path / "t.las").write_bytes(data[: len(data) - 500])
    with pytest.raises(PointCloudError, match="t.las"):
        read_points(tmp_path / "t.las")


def test_e57_round_trip(tmp_path, cloud):
    import pye57

    e57 = pye57.E57(str(tmp_path / "a.e57"), mode="w")
    e57.write_scan_raw(
        {"cartesianX": cloud[:, 0], "cartesianY": cloud[:, 1], "cartesianZ": cloud[:, 2]}
    )
    e57.close()
    _check(read_points(tmp_path / "a.e57"), cloud, "e57", atol=1e-6)


def test_kitti_bin(tmp_path, cloud):
    rec = np.hstack([cloud, np.zeros((len(cloud), 1))]).astype("<f4")
    (tmp_path / "000001.bin").write_bytes(rec.tobytes())
    _check(read_points(tmp_path / "000001.bin"), cloud, "kitti-bin", atol=1e-6)
    (tmp_path / "bad.bin").write_bytes(rec.tobytes()[:-3])
    with pytest.raises(PointCloudError, match="bad.bin.*float32"):
        read_points(tmp_path / "bad.bin")


def test_nonfinite_and_duplicates_are_dropped_and_counted(tmp_path, cloud):
    pts = np.vstack([cloud, cloud[:7], [[np.nan, 0, 0], [0, np.inf, 0], [0, 0, -np.inf]]])
    np.save(tmp_path / "d.npy", pts)
    pc = read_points(tmp_path / "d.npy")
    assert (pc.n_read, pc.n_nonfinite, pc.n_duplicates) == (len(cloud) + 10, 3, 7)
    np.testing.assert_array_equal(pc.points, cloud)  # file order kept


def test_negative_zero_is_a_duplicate_of_zero():
    pc = PointCloud.from_array(np.array([[0.0, 1, 2], [-0.0, 1, 2], [3, 4, 5]]))
    assert pc.n_duplicates == 1 and len(pc.points) == 2


def test_empty_file(tmp_path):
    (tmp_path / "e.ply").write_bytes(b"")
    with pytest.raises(PointCloudError, match="e.ply.*empty"):
        read_points(tmp_path / "e.ply")


def test_text_renamed_laz_is_refused_with_a_reason(tmp_path, cloud):
    np.savetxt(tmp_path / "fake.laz", cloud)
    with pytest.raises(PointCloudError, match=r"fake.laz.*LASF.*text"):
        read_points(tmp_path / "fake.laz")


def test_unknown_suffix_and_missing_file(tmp_path):
    (tmp_path / "a.docx").write_bytes(b"PK\x03\x04 not a cloud")
    with pytest.raises(PointCloudError, match="a.docx.*unknown"):
        read_points(tmp_path / "a.docx")
    with pytest.raises(PointCloudError, match="nope.ply.*no such file"):
        read_points(tmp_path / "nope.ply")


def test_broken_ply_and_pcd(tmp_path):
    (tmp_path / "b.ply").write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 100\n"
        b"property float x\nproperty float y\nproperty float z\n"
        b"end_header\n" + b"\x00" * 30
    )
    with pytest.raises(PointCloudError, match="b.ply"):
        read_points(tmp_path / "b.ply")
    (tmp_path / "b.pcd").write_text(
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n"
        "COUNT 1 1 1\nWIDTH 10\nHEIGHT 1\nPOINTS 10\nDATA ascii\n1 2 3\n"
    )
    with pytest.raises(PointCloudError, match="b.pcd"):
        read_points(tmp_path / "b.pcd")


def test_all_nan_file(tmp_path):
    np.save(tmp_path / "n.npy", np.full((5, 3), np.nan))
    with pytest.raises(PointCloudError, match="n.npy.*no finite"):
        read_points(tmp_path / "n.npy")


def test_sniff_format():
    assert sniff_format(b"ply\nformat ascii 1.0") == "ply"
    assert sniff_format(b"ASTM-E57....") == "e57"
    assert sniff_format(b"\x93NUMPY\x01\x00") == "npy"
    assert sniff_format(b"# .PCD v0.7\nVERSION 0.7") == "pcd"
    assert sniff_format(b"VERSION .7\nFIELDS x y z") == "pcd"
    las = bytearray(b"LASF" + b"\x00" * 200)
    assert sniff_format(bytes(las), "x.las") == "las"
    las[104] = 3 | 0x80
    assert sniff_format(bytes(las), "x.las") == "laz"
    assert sniff_format(b"1 2 3\n4 5 6\n", "p.xyz") == "xyz"
    assert sniff_format(b"1 2 3\n4 5 6\n", "p.laz") is None
    assert sniff_format(b"\x00\x01\x02", "p.bin") == "kitti-bin"
    assert sniff_format(b"\x00\x01\x02", "p.xyz") is None
    assert sniff_format(b"hello", None) is None
