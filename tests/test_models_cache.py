"""The robot models' cache on disk (mjca.io.robot_models): byte-identical to a fresh encoding,
rebuilt when damaged, never in the way."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

import mjca
from mjca.io import robot_models as output


def fresh_models(monkeypatch, source="visual"):
    """The models encoded from the meshes, with no cache of either kind."""
    monkeypatch.setenv("MJCA_CACHE_DIR", "")
    output._MODELS_CACHE.clear()
    models = output.robot_models(mjca.Robot.load("panda"), source)
    output._MODELS_CACHE.clear()
    return models


def models_via(monkeypatch, folder, source="visual"):
    monkeypatch.setenv("MJCA_CACHE_DIR", str(folder))
    output._MODELS_CACHE.clear()  # as in a new process
    return output.robot_models(mjca.Robot.load("panda"), source)


def assert_same(a, b):
    assert list(a) == list(b)
    for link in a:
        x, y = a[link], b[link]
        assert (x.link, x.data, x.media_type, x.source, x.note) == (y.link, y.data, y.media_type, y.source, y.note)
        np.testing.assert_array_equal(x.bounds, y.bounds)


@pytest.mark.parametrize("source", ["visual", "collision"])
def test_models_from_the_disk_cache_equal_a_fresh_encoding(monkeypatch, tmp_path, source):
    expected = fresh_models(monkeypatch, source)
    first = models_via(monkeypatch, tmp_path, source)  # encodes and keeps
    (kept,) = list(tmp_path.glob("robot-models-*.bin"))
    stamp = kept.stat().st_mtime_ns
    second = models_via(monkeypatch, tmp_path, source)  # reads
    assert kept.stat().st_mtime_ns == stamp  # read, not written again
    assert_same(first, expected)
    assert_same(second, expected)
    assert second[next(iter(second))] is not first[next(iter(first))]


def test_a_damaged_cache_file_is_made_again(monkeypatch, tmp_path):
    expected = fresh_models(monkeypatch, "collision")
    models_via(monkeypatch, tmp_path, "collision")
    (kept,) = list(tmp_path.glob("robot-models-*.bin"))
    whole = kept.read_bytes()
    for damaged in (whole[: len(whole) // 2], whole + b"x", b"not json\n" + whole, b""):
        kept.write_bytes(damaged)
        assert_same(models_via(monkeypatch, tmp_path, "collision"), expected)
        assert kept.read_bytes() == whole  # rewritten whole


def test_no_cache_folder_or_an_unwritable_one_is_not_an_error(monkeypatch, tmp_path):
    expected = fresh_models(monkeypatch, "collision")
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert_same(models_via(monkeypatch, blocker / "cache", "collision"), expected)  # cannot be made
    assert list(tmp_path.iterdir()) == [blocker]
    monkeypatch.setenv("MJCA_CACHE_DIR", "")
    assert output.models_cache_dir() is None


def test_a_patched_mesh_loader_is_not_kept_on_disk(monkeypatch, tmp_path):
    real = trimesh.load
    monkeypatch.setattr(trimesh, "load", lambda *a, **k: real(*a, **k))
    models_via(monkeypatch, tmp_path, "collision")
    assert not list(tmp_path.glob("robot-models-*"))


def test_only_the_newest_cache_files_are_kept(monkeypatch, tmp_path):
    for k in range(output._MODELS_FILES_KEPT + 3):
        stale = tmp_path / f"robot-models-old{k:02d}.bin"
        stale.write_bytes(b"{}\n")
        t = 1_000_000_000 + k
        import os

        os.utime(stale, (t, t))
    models_via(monkeypatch, tmp_path, "collision")
    kept = sorted(p.name for p in tmp_path.glob("robot-models-*.bin"))
    assert len(kept) == output._MODELS_FILES_KEPT
    assert "robot-models-old00.bin" not in kept  # the oldest went
    assert f"robot-models-old{output._MODELS_FILES_KEPT + 2:02d}.bin" in kept
    assert not list(tmp_path.glob(".*tmp"))
