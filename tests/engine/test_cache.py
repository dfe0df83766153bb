"""The on-disk cache of geometric tables (``worker.engine.cache``)."""

from __future__ import annotations

import numpy as np
import pytest

from worker.engine import cache


@pytest.fixture()
def folder(tmp_path, monkeypatch):
    monkeypatch.setenv("EDIBLE_CAUSTICS_CACHE_DIR", str(tmp_path))
    return tmp_path


def _builder(calls: list[int], value: float):
    def build():
        calls.append(1)
        return {"a": np.arange(5) * value, "b": np.eye(2)}
    return build


def test_second_call_reads_the_stored_arrays(folder):
    calls: list[int] = []
    first = cache.cached_arrays("t", ("k", 1), ("cache",), _builder(calls, 2.0))
    again = cache.cached_arrays("t", ("k", 1), ("cache",), _builder(calls, 3.0))
    assert len(calls) == 1  # built once; the second came from disk (the builder differs)
    np.testing.assert_array_equal(again["a"], first["a"])
    assert len(list(folder.glob("t-*.npz"))) == 1


def test_another_key_or_corrupt_file_builds_anew(folder):
    calls: list[int] = []
    cache.cached_arrays("t", ("k", 1), ("cache",), _builder(calls, 2.0))
    other = cache.cached_arrays("t", ("k", 2), ("cache",), _builder(calls, 3.0))
    assert len(calls) == 2 and other["a"][1] == 3.0
    for f in folder.glob("t-*.npz"):
        f.write_bytes(b"not an npz")
    again = cache.cached_arrays("t", ("k", 1), ("cache",), _builder(calls, 4.0))
    assert len(calls) == 3 and again["a"][1] == 4.0


def test_off_and_unwritable_folders_still_build(tmp_path, monkeypatch):
    calls: list[int] = []
    monkeypatch.setenv("EDIBLE_CAUSTICS_CACHE_DIR", "off")
    assert cache.cache_dir() is None
    cache.cached_arrays("t", ("k",), ("cache",), _builder(calls, 1.0))
    cache.cached_arrays("t", ("k",), ("cache",), _builder(calls, 1.0))
    assert len(calls) == 2
    blocker = tmp_path / "file"
    blocker.write_text("x")  # a file where the folder should be: nothing can be written
    monkeypatch.setenv("EDIBLE_CAUSTICS_CACHE_DIR", str(blocker / "sub"))
    out = cache.cached_arrays("t", ("k",), ("cache",), _builder(calls, 5.0))
    assert len(calls) == 3 and out["a"][1] == 5.0


def test_keeps_the_most_recently_used(folder, monkeypatch):
    monkeypatch.setattr(cache, "MAX_ENTRIES", 2)
    calls: list[int] = []
    for k in range(4):
        cache.cached_arrays("t", (k,), ("cache",), _builder(calls, float(k)))
    assert len(list(folder.glob("*.npz"))) == 2
    cache.cached_arrays("t", (3,), ("cache",), _builder(calls, 9.0))
    assert len(calls) == 4  # the newest is kept
