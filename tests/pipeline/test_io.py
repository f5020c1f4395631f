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


# ---------------------------------------------------------------- files vs their own headers

_PCD_HEAD = (
    "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {fields}\n"
    "SIZE {sizes}\nTYPE {types}\nCOUNT {counts}\nWIDTH {n}\nHEIGHT 1\n"
    "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {points}\nDATA {data}\n"
)


def _pcd_head(n: int, *, points: int | None = None, data: str = "ascii", extra: int = 0) -> str:
    fields = ["x", "y", "z"] + ["intensity", "ring"][:extra]
    return _PCD_HEAD.format(
        fields=" ".join(fields),
        sizes=" ".join(["4"] * len(fields)),
        types=" ".join(["F"] * len(fields)),
        counts=" ".join(["1"] * len(fields)),
        n=n,
        points=n if points is None else points,
        data=data,
    )


def test_pcldata_ascii_pcd_with_runs_of_spaces(tmp_path):
    """pcldata's ASCII PCDs pad columns with runs of spaces (PCL splits on any
    whitespace run); pypcd4's loadtxt(delimiter=" ") saw 17 columns in
    ``72.250        -18.179        0.850``."""
    rows = [
        "72.250        -18.179        0.850",
        "72.500\t-18.000\t0.900",
        "  73.125   \t -17.5  \t  1.25   ",
    ]
    (tmp_path / "p.pcd").write_text(_pcd_head(3) + "\n".join(rows) + "\n")
    got = read_points(tmp_path / "p.pcd")
    want = [[72.25, -18.179, 0.85], [72.5, -18.0, 0.9], [73.125, -17.5, 1.25]]
    _check(got, np.array(want), "pcd")
    # extra fields (intensity, ring) after x y z, spaces and tabs mixed
    rows = ["1.5     2.5\t\t3.5     17     4", "-1   -2   -3   0.5\t2"]
    (tmp_path / "q.pcd").write_text(_pcd_head(2, extra=2) + "\n".join(rows) + "\n")
    _check(read_points(tmp_path / "q.pcd"), np.array([[1.5, 2.5, 3.5], [-1, -2, -3]]), "pcd")


def test_pcd_x_y_z_found_after_other_fields(tmp_path):
    head = _PCD_HEAD.format(
        fields="intensity normal x y z", sizes="4 4 4 4 4", types="F F F F F",
        counts="1 3 1 1 1", n=2, points=2, data="ascii",
    )  # fmt: skip
    rows = ["9  0 0 1  1 2 3", "8  0 1 0  4 5 6"]
    (tmp_path / "f.pcd").write_text(head + "\n".join(rows) + "\n")
    _check(read_points(tmp_path / "f.pcd"), np.array([[1.0, 2, 3], [4, 5, 6]]), "pcd")


def test_pcd_counts_against_its_header(tmp_path, cloud):
    body = "\n".join(" ".join(f"{v:.6f}" for v in row) for row in cloud[:10]) + "\n"
    (tmp_path / "wh.pcd").write_text(_pcd_head(10, points=12) + body)
    with pytest.raises(PointCloudError, match=r"wh.pcd.*WIDTH x HEIGHT"):
        read_points(tmp_path / "wh.pcd")
    (tmp_path / "short.pcd").write_text(_pcd_head(12) + body)
    with pytest.raises(PointCloudError, match=r"short.pcd.*12 points.*10 rows"):
        read_points(tmp_path / "short.pcd")
    (tmp_path / "huge.pcd").write_text(_pcd_head(10**11) + body)
    with pytest.raises(PointCloudError, match=r"huge.pcd.*truncated"):
        read_points(tmp_path / "huge.pcd")


def test_binary_pcd_shorter_than_its_header_is_refused(tmp_path, cloud):
    rec = cloud.astype("<f4").tobytes()
    (tmp_path / "ok.pcd").write_bytes(_pcd_head(len(cloud), data="binary").encode() + rec)
    _check(read_points(tmp_path / "ok.pcd"), cloud, "pcd", atol=1e-6)
    head = _pcd_head(10**11, data="binary").encode()
    (tmp_path / "huge.pcd").write_bytes(head + rec)
    with pytest.raises(PointCloudError, match=r"huge.pcd.*truncated.*100000000000 points"):
        read_points(tmp_path / "huge.pcd")


def test_binary_compressed_pcd_with_a_lying_size_is_refused(tmp_path, cloud):
    import struct

    head = _pcd_head(10**9, data="binary_compressed").encode()
    # claims 12 GB unpacked from 100 bytes: refused before any buffer is made
    (tmp_path / "lzf.pcd").write_bytes(head + struct.pack("<II", 100, 2**32 - 1) + b"\0" * 100)
    with pytest.raises(PointCloudError, match=r"lzf.pcd.*binary_compressed"):
        read_points(tmp_path / "lzf.pcd")


def _ply_head(fmt: str, n: int, faces: int = 0) -> bytes:
    head = f"ply\nformat {fmt} 1.0\nelement vertex {n}\nproperty float x\nproperty float y\n"
    head += "property float z\n"
    if faces:
        head += f"element face {faces}\nproperty list uchar int vertex_indices\n"
    return (head + "end_header\n").encode()


def test_ascii_ply_with_fewer_rows_than_its_header_is_truncated(tmp_path, cloud):
    rows = "\n".join(" ".join(f"{v:.6f}" for v in p) for p in np.resize(cloud, (1000, 3)))
    (tmp_path / "a.ply").write_bytes(_ply_head("ascii", 5000) + rows.encode() + b"\n")
    with pytest.raises(PointCloudError, match=r"a.ply.*truncated.*5000 vertices.*1000 lines"):
        read_points(tmp_path / "a.ply")
    (tmp_path / "ok.ply").write_bytes(_ply_head("ascii", 1000) + rows.encode() + b"\n")
    assert read_points(tmp_path / "ok.ply").n_read == 1000


def test_binary_ply_shorter_than_count_x_stride_is_truncated(tmp_path, cloud):
    rec = cloud.astype("<f4").tobytes()
    (tmp_path / "b.ply").write_bytes(_ply_head("binary_little_endian", len(cloud) + 1) + rec)
    with pytest.raises(PointCloudError, match=r"b.ply.*truncated.*201 vertices of 12 bytes"):
        read_points(tmp_path / "b.ply")
    (tmp_path / "h.ply").write_bytes(_ply_head("binary_little_endian", 10**11) + rec)
    with pytest.raises(PointCloudError, match=r"h.ply.*truncated"):
        read_points(tmp_path / "h.ply")
    # faces after the vertices count too: 10 faces need at least 10 x 13 bytes
    (tmp_path / "f.ply").write_bytes(_ply_head("binary_little_endian", len(cloud), 10) + rec)
    with pytest.raises(PointCloudError, match=r"f.ply.*truncated"):
        read_points(tmp_path / "f.ply")


def test_las_scale_and_offset_from_the_header(tmp_path):
    """x = X * scale + offset, per axis, with the header's numbers."""
    import laspy

    hdr = laspy.LasHeader(point_format=3, version="1.2")
    hdr.scales = [0.01, 0.02, 0.5]
    hdr.offsets = [500_000.0, 5_400_000.0, 100.0]
    las = laspy.LasData(hdr)
    ints = np.array([[0, 0, 0], [100, 200, 3], [-7, 12345, -4]], dtype=np.int32)
    las.X, las.Y, las.Z = ints.T
    las.write(tmp_path / "s.las")
    raw = laspy.read(tmp_path / "s.las")
    np.testing.assert_array_equal(np.stack([raw.X, raw.Y, raw.Z], axis=1), ints)  # as stored
    pc = read_points(tmp_path / "s.las")
    want = ints * [0.01, 0.02, 0.5] + [500_000.0, 5_400_000.0, 100.0]
    np.testing.assert_allclose(pc.points + pc.offset, want, rtol=0, atol=1e-9)


def test_las_claiming_more_points_than_the_file_holds_is_refused(tmp_path, cloud):
    """A 2^32-1 point count in a few-KB file: refused from the header, never a MemoryError."""
    import laspy

    las = laspy.create(point_format=3, file_version="1.2")
    las.x, las.y, las.z = (cloud * 100).T
    las.write(tmp_path / "c.las")
    data = bytearray((tmp_path / "c.las").read_bytes())
    data[107:111] = (2**32 - 1).to_bytes(4, "little")  # legacy number of point records
    (tmp_path / "c.las").write_bytes(bytes(data))
    with pytest.raises(PointCloudError, match=r"c.las.*4294967295 points"):
        read_points(tmp_path / "c.las")


def test_npy_header_shape_beyond_the_file_is_refused(tmp_path, cloud):
    import io

    head = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        head, {"descr": "<f8", "fortran_order": False, "shape": (10**11, 3)}
    )
    (tmp_path / "n.npy").write_bytes(head.getvalue() + cloud.tobytes())
    with pytest.raises(PointCloudError, match=r"n.npy.*truncated.*100000000000"):
        read_points(tmp_path / "n.npy")
