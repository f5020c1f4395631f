"""Upload validation: real scans pass; empty, truncated and mislabelled files fail with a reason."""

from __future__ import annotations

import shutil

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
