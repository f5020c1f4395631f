"""Fixtures shared by the pipeline tests."""

from __future__ import annotations

import pytest

import pipeline.reconstruct as R


@pytest.fixture
def standins(monkeypatch):
    """The whole pipeline with cheap, exact stand-ins: the nearest-point distance
    as the network and marching cubes as the extractor (``test_reconstruct``)."""
    from tests.pipeline.test_reconstruct import NearestPoint, marching_cubes

    net = NearestPoint()
    monkeypatch.setattr(R, "_load_predictor", lambda weights, device: net)
    monkeypatch.setattr(R, "_extract", marching_cubes)
    return net
