"""Shared test set-up: every test gets a cell cache of its own, never the user's."""

import pytest


@pytest.fixture(autouse=True)
def _own_cell_cache(tmp_path_factory, monkeypatch):
    # run and table read and write results in a cache folder by default (simt_raycast.cellcache): a
    # test must neither see another test's results nor leave any in the user's cache directory
    monkeypatch.setenv("SIMT_RAYCAST_CACHE", str(tmp_path_factory.mktemp("cell-cache")))
