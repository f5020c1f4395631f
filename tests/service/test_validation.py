"""Upload validation: real scans pass; empty, truncated and mislabelled files fail with a reason."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from service.validation import InvalidUpload, validate_mesh, validate_scan
from tests.paths import MESHES, SCANS


def _check(path, name=None):
    return validate_scan(path, filename=name or path.name, size=path.stat().st_size)


@pytest.mark.parametrize(
    "name", ["laspy_simple.las", "laspy_fullwave.laz", "pcl_lamppost.pcd", "geoudf_MGN.ply"]
)
def test_real_scans_pass(name):
    info = _check(SCANS / name)
    assert info.points > 100
    assert info.format == name.rsplit(".", 1)[1]


def test_empty(tmp_path):
    p = tmp_path / "e.las"
    p.write_bytes(b"")
    with pytest.raises(InvalidUpload, match="empty"):
        _check(p)


def test_truncated_las(tmp_path):
    p = tmp_path / "cut.las"
    data = (SCANS / "laspy_simple.las").read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(InvalidUpload, match="cut.las") as err:
        _check(p)
    assert "tmp" not in str(err.value).split(":")[0]


def test_text_renamed_laz(tmp_path):
    p = tmp_path / "fake.laz"
    p.write_text("1 2 3\n4 5 6\n" * 100)
    with pytest.raises(InvalidUpload, match="fake.laz"):
        _check(p)


def test_message_names_the_client_file_not_the_temp_file(tmp_path):
    p = tmp_path / "geola-up-abc123.las"
    p.write_bytes(b"LASF" + b"\0" * 50)
    with pytest.raises(InvalidUpload) as err:
        _check(p, "survey.las")
    assert "survey.las" in str(err.value) and "geola-up-abc123" not in str(err.value)


def test_gt_mesh(tmp_path):
    assert validate_mesh(MESHES / "fandisk.obj", filename="fandisk.obj", size=1) > 100
    bad = tmp_path / "x.obj"
    shutil.copyfile(SCANS / "laspy_simple.las", bad)
    with pytest.raises(InvalidUpload):
        validate_mesh(bad, filename="x.obj", size=bad.stat().st_size)
    with pytest.raises(InvalidUpload, match="must be one of"):
        validate_mesh(bad, filename="x.las", size=10)


# hostile and degenerate files, made here -------------------------------------------------


def _npy(tmp_path, pts, name="c.npy"):
    p = tmp_path / name
    np.save(p, np.asarray(pts, dtype=np.float64))
    return p


@pytest.mark.parametrize(
    ("pts", "reason"),
    [
        (np.zeros((1, 3)), "identical"),
        (np.random.default_rng(0).random((3, 3)), "at least 10"),
        (np.full((5000, 3), 7.0), "all 1 points are identical"),
    ],
)
def test_degenerate_clouds(tmp_path, pts, reason):
    with pytest.raises(InvalidUpload, match=reason):
        _check(_npy(tmp_path, pts))


def test_degenerate_clouds_past_the_full_parse_size(tmp_path):
    """Header + sample path (a threshold of 0 bytes): identical points are still refused."""
    p = _npy(tmp_path, np.full((5000, 3), 7.0))
    with pytest.raises(InvalidUpload, match="identical"):
        validate_scan(p, filename="c.npy", size=p.stat().st_size, full_parse_bytes=0)
    good = _npy(tmp_path, np.random.default_rng(0).random((5000, 3)), "g.npy")
    info = validate_scan(good, filename="g.npy", size=good.stat().st_size, full_parse_bytes=0)
    assert info.sampled and info.points == 5000


def test_ascii_ply_whose_header_says_more_vertices_than_its_body(tmp_path):
    p = tmp_path / "short.ply"
    rows = "".join(f"{i} {i % 7} {i % 3}\n" for i in range(1000))
    header = "ply\nformat ascii 1.0\nelement vertex 5000\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    p.write_text(header + rows)
    with pytest.raises(InvalidUpload, match="truncated"):
        _check(p)


def _forged_las(tmp_path, count: int):
    import laspy

    las = laspy.LasData(laspy.LasHeader(point_format=3, version="1.2"))
    xyz = np.random.default_rng(0).random((1000, 3)) * 10
    las.x, las.y, las.z = xyz.T
    p = tmp_path / "forged.las"
    las.write(p)
    data = bytearray(p.read_bytes())
    data[107:111] = min(count, 2**32 - 1).to_bytes(4, "little")  # LAS 1.2 point count
    p.write_bytes(bytes(data))
    return p


@pytest.mark.parametrize("count", [150_000_000, 2**32 - 1])
@pytest.mark.parametrize("full", [True, False])
def test_forged_las_count_is_refused_at_once(tmp_path, count, full):
    import time

    p = _forged_las(tmp_path, count)
    t0 = time.perf_counter()
    with pytest.raises(InvalidUpload, match="forged.las: .*points"):
        validate_scan(
            p,
            filename="forged.las",
            size=p.stat().st_size,
            full_parse_bytes=(1 << 30) if full else 0,
        )
    assert time.perf_counter() - t0 < 1.0


def test_npy_header_of_1e11_points_is_refused(tmp_path):
    p = tmp_path / "huge.npy"
    with open(p, "wb") as fh:
        np.lib.format.write_array_header_1_0(
            fh, {"descr": "<f8", "fortran_order": False, "shape": (10**11, 3)}
        )
        fh.write(b"\0" * 4096)
    for full in (1 << 30, 0):
        with pytest.raises(InvalidUpload, match="huge.npy"):
            validate_scan(p, filename="huge.npy", size=p.stat().st_size, full_parse_bytes=full)


def test_zero_area_gt_mesh(tmp_path):
    import trimesh

    p = tmp_path / "flat.obj"
    trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]], process=False).export(p)
    with pytest.raises(InvalidUpload, match="zero area"):
        validate_mesh(p, filename="flat.obj", size=p.stat().st_size)


def test_validation_slots_bound_concurrency():
    import threading

    from service.validation import ValidationBusy, validation_slot

    held = threading.Event()
    release = threading.Event()

    def hold():
        with validation_slot(1):
            held.set()
            release.wait(5)

    t = threading.Thread(target=hold)
    t.start()
    held.wait(5)
    with pytest.raises(ValidationBusy):
        with validation_slot(1, timeout=0.2):
            pass
    release.set()
    t.join()
    with validation_slot(1, timeout=1):
        pass


def test_validation_does_not_import_torch():
    """The API checks uploads in its own process: importing the reconstruction (torch)
    there cost 200 MB of API memory and seconds per first upload."""
    import subprocess
    import sys

    code = (
        "import sys, os; from core.config import get_settings; "
        "from service.validation import validate_upload; "
        f"p = {str(SCANS / 'laspy_autzen_trim.laz')!r}; "
        "validate_upload(get_settings(), p, filename='a.laz', size=os.path.getsize(p)); "
        "print(sorted(m for m in ('torch', 'open3d') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
