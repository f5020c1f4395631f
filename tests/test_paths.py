from tests.paths import EXAMPLE, MESHES, SCANS


def test_shared_data_and_bundled_example_present():
    assert any(MESHES.iterdir()) and any(SCANS.iterdir())
    # the bundled example stays small (the issue caps it at a few hundred KB)
    assert 10_000 < EXAMPLE.stat().st_size < 400_000
