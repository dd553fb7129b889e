"""FolderStore: dictionary rule, VLAD search, atomic persistence (real files, real FAISS)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from lcd.errors import InvalidInput, NotFound
from lcd.server.submaps import FolderStore, StoreError, atomic_write, build_index, check_id, fit_pca, train_dictionary
from lcd.vlad import vlad

D = 16
MODEL = {"model": "m", "point_encoder_sha256": "abc"}


def unit(rng, n: int, d: int = D) -> np.ndarray:
    x = rng.standard_normal((n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def store(root, **kw) -> FolderStore:
    return FolderStore(root, D, MODEL, clusters=kw.pop("clusters", 8), seed=kw.pop("seed", 0))


def add(s: FolderStore, sid: str, desc: np.ndarray, meta: dict | None = None) -> dict:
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
        (tmp_path / "sites" / "default" / ".half.npz.x1y2.tmp").write_bytes(b"torn write")
        again = store(tmp_path)
        assert [r["id"] for r in again.list()] == ["kept"]
        assert not list((tmp_path / "sites" / "default").glob(".*.tmp"))

    def test_another_model_is_refused(self, tmp_path):
        store(tmp_path)
        with pytest.raises(StoreError, match="another model"):
            FolderStore(tmp_path, D, {"model": "other", "point_encoder_sha256": "def"}, clusters=8)


class TestFeatures:
    def test_stored_with_the_submap_and_read_back_after_reopen(self, tmp_path):
        from lcd.maps import LiftedFeatures

        rng = np.random.default_rng(5)
        s = store(tmp_path)
        feats = LiftedFeatures("sift", rng.random((30, 3)).astype(np.float32), rng.random((30, 128)).astype(np.float32))
        record = s.add("kf", unit(rng, 60), np.zeros((60, 3), np.float32), {}, num_points=600, features=feats)
        add(s, "bare", unit(rng, 60))
        assert record["features"] == {"kind": "sift", "count": 30, "dim": 128} and "features" not in s.get("bare")
        again = store(tmp_path)
        got = again.features("kf")
        assert got.kind == "sift"
        np.testing.assert_array_equal(got.xyz, feats.xyz)
        np.testing.assert_array_equal(got.descriptors, feats.descriptors)
        assert again.features("bare") is None and again.map_data("bare").features is None
        data = again.map_data("kf")
        assert data.descriptors.shape == (60, D) and len(data.features) == 30

    def test_the_registration_cloud_is_stored_and_read_on_request(self, tmp_path):
        rng = np.random.default_rng(8)
        s = store(tmp_path)
        cloud = np.c_[rng.random((500, 3)), rng.random((500, 3))].astype(np.float32)
        record = s.add("c", unit(rng, 60), np.zeros((60, 3), np.float32), {}, num_points=500, cloud=cloud)
        add(s, "old", unit(rng, 60))  # a submap stored without one (an older release)
        assert record["cloud"] == {"count": 500} and "cloud" not in s.get("old")
        again = store(tmp_path)
        np.testing.assert_array_equal(again.cloud("c"), cloud)
        assert again.map_data("c").cloud is None  # read only when asked for: a photo query does not need it
        np.testing.assert_array_equal(again.map_data("c", with_cloud=True).cloud, cloud)
        assert again.cloud("old") is None and again.map_data("old", with_cloud=True).cloud is None
        with pytest.raises(InvalidInput, match=r"registration cloud must be \(N, 6\)"):
            s.add("bad", unit(rng, 60), np.zeros((60, 3), np.float32), {}, num_points=1, cloud=cloud[:, :3])
        with pytest.raises(NotFound):
            s.cloud("missing")

    def test_replace_without_features_drops_them(self, tmp_path):
        from lcd.maps import LiftedFeatures

        rng = np.random.default_rng(6)
        s = store(tmp_path)
        feats = LiftedFeatures("sift", np.zeros((4, 3), np.float32), np.zeros((4, 128), np.float32))
        s.add("x", unit(rng, 60), np.zeros((60, 3), np.float32), {}, num_points=1, features=feats)
        add(s, "x", unit(rng, 60))
        assert s.features("x") is None and "features" not in s.get("x")

    def test_exception(self, tmp_path):
        from lcd.maps import LiftedFeatures

        rng = np.random.default_rng(7)
        bad = LiftedFeatures("sift", np.zeros((4, 3), np.float32), np.zeros((5, 128), np.float32))
        with pytest.raises(InvalidInput, match="features need xyz"):
            store(tmp_path).add("x", unit(rng, 60), np.zeros((60, 3), np.float32), {}, num_points=1, features=bad)
        with pytest.raises(NotFound):
            store(tmp_path).features("missing")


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
        assert not (tmp_path / "sites" / "default" / "a.npz").exists()
        assert [h["id"] for h in s.search(a, k=5)] == ["b"] and s.index.ntotal == 1


# ----------------------------------------------------------------------------- index choice
@pytest.fixture
def one_faiss_thread():
    """FAISS on one OpenMP thread, as the service runs it (faiss_threads = 1): on busy cores its
    thread team spins and a one-vector add can take 100x longer."""
    import faiss

    before = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)
    yield
    faiss.omp_set_num_threads(before)


PLACES = 8


def place_views(seed: int, n: int, k: int = 40) -> list[tuple[int, np.ndarray]]:
    """n descriptor sets of k descriptors, each a noisy view of one of PLACES prototype sets (clustered VLADs)."""
    rng = np.random.default_rng(seed)
    protos = [rng.standard_normal((k, D)).astype(np.float32) for _ in range(PLACES)]
    out = []
    for i in range(n):
        x = protos[i % PLACES] + 0.3 * rng.standard_normal((k, D)).astype(np.float32)
        out.append((i % PLACES, x / np.linalg.norm(x, axis=1, keepdims=True)))
    return out


def ivf_store(root, threshold: int = 24, background: bool = False) -> FolderStore:
    """Rebuilds on the caller's thread by default, so each test sees the switch at the write that makes it."""
    return FolderStore(root, D, MODEL, clusters=8, seed=0, ivf_threshold=threshold, pca_dim=24, nprobe=4, background_rebuilds=background)


def fill(s: FolderStore, views) -> dict[str, np.ndarray]:
    sets = {}
    for i, (place, desc) in enumerate(views):
        sets[f"s{i:03d}"] = desc
        add(s, f"s{i:03d}", desc, {"place": place})
    return sets


class TestIds:
    def test_whole_match_only(self):
        for bad in ("room\n", "room\n1", " room", "-room", "room/../x", "", "x" * 129):
            with pytest.raises(InvalidInput):
                check_id(bad)
        assert check_id("Room-1.a_b") == "Room-1.a_b"

    def test_ids_that_differ_in_case_never_share_a_file(self, tmp_path):
        s = store(tmp_path)
        views = place_views(9, 2)
        add(s, "Room", views[0][1], {"k": "upper"})
        add(s, "room", views[1][1], {"k": "lower"})
        files = sorted(p.name.lower() for p in (tmp_path / "sites" / "default").glob("*.npz"))
        assert len(files) == len(set(files)) == 2  # distinct even on a case-insensitive volume
        again = store(tmp_path)
        assert again.get("Room")["metadata"] == {"k": "upper"} and again.get("room")["metadata"] == {"k": "lower"}

    def test_files_of_the_older_layout_load_and_are_replaced(self, tmp_path):
        s = store(tmp_path)
        views = place_views(10, 2)
        add(s, "old", views[0][1])
        new_path = next((tmp_path / "sites" / "default").glob("*.npz"))
        with np.load(new_path) as z:  # an older file: named <id>.npz, no stored VLAD
            legacy = {k: z[k] for k in ("descriptors", "keypoints", "record")}
        new_path.unlink()
        np.savez(tmp_path / "sites" / "default" / "old.npz", **legacy)
        again = store(tmp_path)
        assert again.search(views[0][1], k=1)[0]["id"] == "old"
        add(again, "old", views[1][1], {"v": 2})
        assert [p.name for p in (tmp_path / "sites" / "default").glob("*.npz")] != ["old.npz"] and len(list((tmp_path / "sites" / "default").glob("*.npz"))) == 1
        assert store(tmp_path).get("old")["metadata"] == {"v": 2}


class TestIndexChoice:
    def test_small_store_is_exact(self, tmp_path):
        info = store(tmp_path).index_info
        assert info["kind"] == "flat" and info["threshold"] == 100_000 and info["dim"] == 8 * D

    def test_switches_at_the_threshold_and_keeps_every_submap(self, tmp_path, one_faiss_thread):
        s = ivf_store(tmp_path)
        kinds = []
        for i, (place, desc) in enumerate(place_views(0, 30)):
            add(s, f"s{i:03d}", desc, {"place": place})
            kinds.append(s.index_info["kind"])
        assert kinds == ["flat"] * 23 + ["ivf"] * 7
        info = s.index_info  # the PCA was fitted on the 24 vectors present at the switch: 23 directions
        assert info["size"] == len(s) == 30 and info["reduced_dim"] == 23 and info["nlist"] == round(4 * np.sqrt(24)) and info["nprobe"] == 4
        assert len(list((tmp_path / "sites" / "default").glob("*.npz"))) == 30

    def test_ivf_ranks_like_exact_search_on_clustered_data(self, tmp_path, one_faiss_thread):
        views = place_views(1, 40)
        exact, ivf = store(tmp_path / "exact"), ivf_store(tmp_path / "ivf")
        fill(exact, views)
        fill(ivf, views)
        assert exact.index_info["kind"] == "flat" and ivf.index_info["kind"] == "ivf"
        overlap, same_place = [], []
        for place, q in place_views(1, 40 + 2 * PLACES)[40:]:  # fresh views of the same places
            he, hi = exact.search(q, k=5), ivf.search(q, k=5)
            overlap.append(len({h["id"] for h in he} & {h["id"] for h in hi}) / 5)
            same_place.append(hi[0]["metadata"]["place"] == he[0]["metadata"]["place"] == place)
            # the reduced score keeps only the retained directions of |x - y|^2: never below the VLAD inner product
            full = {h["id"]: h["score"] for h in exact.search(q, k=40)}
            assert all(h["score"] >= full[h["id"]] - 1e-5 for h in hi)
        assert np.mean(overlap) >= 0.8 and all(same_place)

    def test_reopen_rebuilds_ivf_from_the_files(self, tmp_path, one_faiss_thread):
        s = ivf_store(tmp_path)
        sets = fill(s, place_views(3, 30))
        records = s.list()
        again, twice = ivf_store(tmp_path), ivf_store(tmp_path)
        assert again.index_info["kind"] == "ivf" and again.list() == records and again.index.ntotal == 30
        for sid, desc in sets.items():  # every stored submap is found from its own descriptors
            assert again.search(desc, k=1)[0]["id"] == sid
        q = sets["s007"]
        assert again.search(q, k=10) == twice.search(q, k=10)  # the rebuild is deterministic
        # a reopen with the default threshold serves the same files exactly
        assert store(tmp_path).index_info["kind"] == "flat" and len(store(tmp_path)) == 30

    def test_remove_and_replace_while_ivf(self, tmp_path, one_faiss_thread):
        s = ivf_store(tmp_path)
        sets = fill(s, place_views(4, 30))
        for sid in ("s000", "s001", "s002"):
            s.remove(sid)
        new = place_views(5, 1)[0][1]
        add(s, "s010", new, {"replaced": True})
        assert s.index_info["kind"] == "ivf" and len(s) == s.index.ntotal == 27
        hits = s.search(new, k=27)
        assert hits[0]["id"] == "s010" and hits[0]["metadata"] == {"replaced": True}
        assert {h["id"] for h in hits}.isdisjoint({"s000", "s001", "s002"}) and len({h["id"] for h in hits}) == len(hits)
        assert s.search(sets["s020"], k=1)[0]["id"] == "s020"

    def test_drops_back_to_exact_below_half_the_threshold(self, tmp_path, one_faiss_thread):
        s = ivf_store(tmp_path)
        sets = fill(s, place_views(6, 24))
        kinds = []
        for i in range(14):  # 24 -> 10 submaps; the hysteresis keeps IVF down to 12
            s.remove(f"s{i:03d}")
            kinds.append(s.index_info["kind"])
        assert kinds == ["ivf"] * 12 + ["flat"] * 2
        q = sets["s020"]
        hits = s.search(q, k=3)
        assert hits[0]["id"] == "s020" and hits[1]["score"] == pytest.approx(float(vlad(q, s.centers) @ vlad(sets[hits[1]["id"]], s.centers)), abs=1e-5)

    def test_retrains_when_the_store_doubles(self, tmp_path, one_faiss_thread):
        s = ivf_store(tmp_path, threshold=16)
        views = place_views(7, 33)
        for i, (place, desc) in enumerate(views):
            add(s, f"s{i:03d}", desc)
            if i + 1 == 31:
                assert s.index_info["trained_on"] == 16 and s.index_info["nlist"] == 16
        assert s.index_info["trained_on"] == 32 and s.index_info["nlist"] == round(4 * np.sqrt(32)) and s.index.ntotal == 33

    def test_background_rebuild_keeps_the_writes_made_meanwhile(self, tmp_path, one_faiss_thread):
        """The regrow of an IVF index runs on its own thread; puts and deletes during it end up in the new index."""
        s = ivf_store(tmp_path, threshold=16, background=True)
        views = place_views(8, 40)
        sets = fill(s, views[:31])
        s.close()
        assert s.index_info["kind"] == "ivf" and s.index_info["trained_on"] == 16
        gate, entered = threading.Event(), threading.Event()
        read = s.vlads._vectors

        def slow(ids):  # the rebuild reads the stored VLADs here: hold it until the writes below are done
            entered.set()
            gate.wait(30)
            return read(ids)

        s.vlads._vectors = slow
        add(s, "s031", views[31][1])  # 32 submaps: twice the trained size, so a regrow starts
        assert entered.wait(30) and s.index_info["rebuilding"]
        add(s, "late-a", views[32][1], {"late": True})
        s.remove("s000")
        add(s, "s001", views[33][1], {"replaced": True})
        assert s.search(views[32][1], k=1)[0]["id"] == "late-a"  # the old index serves meanwhile
        gate.set()
        s.close()
        assert s.vlads.rebuilds >= 1 and not s.index_info["rebuilding"] and s.index_info["trained_on"] >= 31  # s000 went meanwhile
        assert s.index.ntotal == len(s) == 32
        assert s.search(views[32][1], k=1)[0]["id"] == "late-a"
        assert s.search(views[33][1], k=1)[0]["metadata"] == {"replaced": True}
        assert "s000" not in {h["id"] for h in s.search(sets["s000"], k=32)}

    def test_bad_settings(self, tmp_path):
        with pytest.raises(ValueError, match="ivf_threshold"):
            FolderStore(tmp_path, D, MODEL, clusters=8, ivf_threshold=4)


class TestFitPca:
    def test_orthonormal_top_directions(self):
        rng = np.random.default_rng(0)
        x = (rng.standard_normal((300, 40)) * np.linspace(5, 0.1, 40)).astype(np.float32)
        mean, comps = fit_pca(x, 6)
        np.testing.assert_allclose(comps.T @ comps, np.eye(6), atol=1e-4)
        _, _, vt = np.linalg.svd(x - x.mean(0), full_matrices=False)
        # the same subspace as the top-6 right singular vectors
        np.testing.assert_allclose(np.abs(comps.T @ vt[:6].T), np.eye(6), atol=1e-3)
        np.testing.assert_allclose(mean, x.mean(0), atol=1e-5)

    def test_fewer_vectors_than_dimensions(self):
        x = np.random.default_rng(1).standard_normal((10, 500)).astype(np.float32)
        _, comps = fit_pca(x, 64)
        assert comps.shape == (500, 9)  # 10 centred vectors span 9 directions

    def test_exception(self):
        with pytest.raises(ValueError, match="n >= 2"):
            fit_pca(np.zeros((1, 5), np.float32), 2)


class TestBuildIndex:
    def test_too_few_vectors_for_ivf_build_exact(self):
        x = unit(np.random.default_rng(0), 5, 32)
        index = build_index("ivf", 32, [(np.arange(5), x)])
        assert index.kind == "flat" and index.ntotal == 5

    def test_unknown_kind(self):
        with pytest.raises(ValueError, match="'flat' or 'ivf'"):
            build_index("hnsw", 32, [])
