"""The on-disk cache of geometric tables (``worker.engine.geometry.cache``)."""

from __future__ import annotations

import numpy as np
import pytest

from worker.engine.geometry import cache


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
    first = cache.cached_arrays("t", ("k", 1), ("geometry.cache",), _builder(calls, 2.0))
    again = cache.cached_arrays("t", ("k", 1), ("geometry.cache",), _builder(calls, 3.0))
    assert len(calls) == 1  # built once; the second came from disk (the builder differs)
    np.testing.assert_array_equal(again["a"], first["a"])
    assert len(list(folder.glob("t-*.npz"))) == 1


def test_another_key_or_corrupt_file_builds_anew(folder):
    calls: list[int] = []
    cache.cached_arrays("t", ("k", 1), ("geometry.cache",), _builder(calls, 2.0))
    other = cache.cached_arrays("t", ("k", 2), ("geometry.cache",), _builder(calls, 3.0))
    assert len(calls) == 2 and other["a"][1] == 3.0
    for f in folder.glob("t-*.npz"):
        f.write_bytes(b"not an npz")
    again = cache.cached_arrays("t", ("k", 1), ("geometry.cache",), _builder(calls, 4.0))
    assert len(calls) == 3 and again["a"][1] == 4.0


def test_off_and_unwritable_folders_still_build(tmp_path, monkeypatch):
    calls: list[int] = []
    monkeypatch.setenv("EDIBLE_CAUSTICS_CACHE_DIR", "off")
    assert cache.cache_dir() is None
    cache.cached_arrays("t", ("k",), ("geometry.cache",), _builder(calls, 1.0))
    cache.cached_arrays("t", ("k",), ("geometry.cache",), _builder(calls, 1.0))
    assert len(calls) == 2
    blocker = tmp_path / "file"
    blocker.write_text("x")  # a file where the folder should be: nothing can be written
    monkeypatch.setenv("EDIBLE_CAUSTICS_CACHE_DIR", str(blocker / "sub"))
    out = cache.cached_arrays("t", ("k",), ("geometry.cache",), _builder(calls, 5.0))
    assert len(calls) == 3 and out["a"][1] == 5.0


def test_keeps_the_most_recently_used(folder, monkeypatch):
    """Reading an entry makes it the most recently used: the entry evicted is the one least
    recently read or written, not the first written. The entries' times are set apart by hand
    (a minute each), so the order does not rest on the clock's resolution."""
    import os
    import time

    monkeypatch.setattr(cache, "MAX_ENTRIES", 2)
    calls: list[int] = []
    paths = []
    for k in range(2):
        cache.cached_arrays("t", (k,), ("geometry.cache",), _builder(calls, float(k)))
        (new,) = set(folder.glob("*.npz")) - set(paths)
        paths.append(new)
    long_ago = time.time() - 3600
    for age, path in enumerate(paths):  # entry 0 written first, entry 1 a minute later
        os.utime(path, (long_ago + 60 * age, long_ago + 60 * age))
    read = cache.cached_arrays("t", (0,), ("geometry.cache",), _builder(calls, 7.0))
    assert len(calls) == 2 and read["a"][1] == 0.0  # from disk: now the most recently used
    cache.cached_arrays("t", (2,), ("geometry.cache",), _builder(calls, 2.0))  # over the limit
    assert len(calls) == 3 and len(list(folder.glob("*.npz"))) == 2
    assert paths[0].exists(), "the entry read last was evicted (first written, not LRU)"
    assert not paths[1].exists()
    again = cache.cached_arrays("t", (0,), ("geometry.cache",), _builder(calls, 8.0))
    assert len(calls) == 3 and again["a"][1] == 0.0
    cache.cached_arrays("t", (1,), ("geometry.cache",), _builder(calls, 1.0))
    assert len(calls) == 4  # the least recently used one was built anew


def test_the_printed_grid_names_modules_that_exist():
    """The printed grid's entries are keyed by the source of the modules it names (by their
    path under ``worker.engine``): every one of them is a file, so a module moved again fails
    here and not in a design."""
    from worker.engine.render import printed

    assert len(printed._GRID_MODULES) == 5
    assert len(cache._code_version(printed._GRID_MODULES)) == 16
    assert printed._GRID_MODULES[0] == printed.__name__.removeprefix("worker.engine.")
