"""SubmapStore: dictionary rule, VLAD search, atomic persistence (real files, real FAISS)."""

from __future__ import annotations

import numpy as np
import pytest

from lcd.server.errors import InvalidInput, NotFound
from lcd.server.submaps import StoreError, SubmapStore, atomic_write, check_id, train_dictionary
from lcd.vlad import vlad

D = 16
MODEL = {"model": "m", "point_encoder_sha256": "abc"}


def unit(rng, n: int, d: int = D) -> np.ndarray:
    x = rng.standard_normal((n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def store(root, **kw) -> SubmapStore:
    return SubmapStore(root, D, MODEL, clusters=kw.pop("clusters", 8), seed=kw.pop("seed", 0))


def add(s: SubmapStore, sid: str, desc: np.ndarray, meta: dict | None = None) -> dict:
    return s.add(sid, desc, np.zeros((len(desc), 3), np.float32), meta or {}, num_points=10 * len(desc))


class TestAtomicWrite:
    def test_replaces_content_and_leaves_no_temp(self, tmp_path):
        p = tmp_path / "f.bin"
        atomic_write(p, lambda f: f.write(b"one"))
        atomic_write(p, lambda f: f.write(b"two"))
        assert p.read_bytes() == b"two" and [q.name for q in tmp_path.iterdir()] == ["f.bin"]

    def test_failed_write_keeps_the_old_file(self, tmp_path):
        p = tmp_path / "f.bin"
        atomic_write(p, lambda f: f.write(b"old"))

        def boom(f):
            f.write(b"half")
            raise OSError("disk full")

        with pytest.raises(OSError):
            atomic_write(p, boom)
        assert p.read_bytes() == b"old" and [q.name for q in tmp_path.iterdir()] == ["f.bin"]


class TestTrainDictionary:
    def test_deterministic_for_a_seed(self):
        x = unit(np.random.default_rng(0), 500)
        np.testing.assert_array_equal(train_dictionary(x, 8, seed=3), train_dictionary(x, 8, seed=3))

    def test_needs_as_many_descriptors_as_words(self):
        with pytest.raises(InvalidInput, match="at least 8"):
            train_dictionary(unit(np.random.default_rng(0), 7), 8, seed=0)


class TestAdd:
    def test_first_submap_fits_the_dictionary_once(self, tmp_path):
        rng = np.random.default_rng(1)
        s = store(tmp_path)
        with pytest.raises(InvalidInput, match="first submap"):
            add(s, "tiny", unit(rng, 5))
        add(s, "a", unit(rng, 200))
        centers = s.centers.copy()
        add(s, "b", unit(rng, 3))  # later submaps may be small; the dictionary does not move
        np.testing.assert_array_equal(s.centers, centers)
        np.testing.assert_array_equal(np.load(tmp_path / "dictionary.npy"), centers)

    def test_bad_id(self, tmp_path):
        for bad in ["", "../x", ".hidden", "a/b", "x" * 129, 5]:
            with pytest.raises(InvalidInput, match="submap id"):
                check_id(bad)


class TestSearch:
    def test_own_descriptors_find_their_submap(self, tmp_path):
        rng = np.random.default_rng(2)
        s = store(tmp_path)
        sets = {f"s{i}": unit(rng, 150) for i in range(4)}
        for sid, desc in sets.items():
            add(s, sid, desc, {"i": sid})
        for sid, desc in sets.items():
            hits = s.search(desc, k=4)
            assert hits[0]["id"] == sid and hits[0]["metadata"] == {"i": sid}
            assert hits[0]["score"] == pytest.approx(1.0, abs=1e-5)
            assert [h["score"] for h in hits] == sorted((h["score"] for h in hits), reverse=True)
            # the score is the inner product of the two VLAD vectors
            other = hits[1]["id"]
            assert hits[1]["score"] == pytest.approx(float(vlad(desc, s.centers) @ vlad(sets[other], s.centers)), abs=1e-5)

    def test_empty_store_finds_nothing(self, tmp_path):
        assert store(tmp_path).search(unit(np.random.default_rng(0), 10), k=3) == []


class TestPersistence:
    def test_reopen_restores_records_and_scores(self, tmp_path):
        rng = np.random.default_rng(3)
        s = store(tmp_path)
        for i in range(3):
            add(s, f"s{i}", unit(rng, 100), {"i": i})
        s.remove("s1")
        q = unit(rng, 50)
        before, hits = s.list(), s.search(q, k=5)
        again = store(tmp_path)
        assert again.list() == before and [r["id"] for r in before] == ["s0", "s2"]
        assert again.search(q, k=5) == hits

    def test_crash_leftovers_are_ignored(self, tmp_path):
        rng = np.random.default_rng(4)
        add(store(tmp_path), "kept", unit(rng, 100))
        (tmp_path / "submaps" / ".half.npz.x1y2.tmp").write_bytes(b"torn write")
        again = store(tmp_path)
        assert [r["id"] for r in again.list()] == ["kept"]
        assert not list((tmp_path / "submaps").glob(".*.tmp"))

    def test_another_model_is_refused(self, tmp_path):
        store(tmp_path)
        with pytest.raises(StoreError, match="another model"):
            SubmapStore(tmp_path, D, {"model": "other", "point_encoder_sha256": "def"}, clusters=8)


class TestRemove:
    def test_unknown_is_not_found(self, tmp_path):
        with pytest.raises(NotFound, match="nope"):
            store(tmp_path).remove("nope")

    def test_file_and_index_entry_go(self, tmp_path):
        rng = np.random.default_rng(5)
        s = store(tmp_path)
        a = unit(rng, 100)
        add(s, "a", a)
        add(s, "b", unit(rng, 100))
        s.remove("a")
        assert not (tmp_path / "submaps" / "a.npz").exists()
        assert [h["id"] for h in s.search(a, k=5)] == ["b"] and s.index.ntotal == 1
