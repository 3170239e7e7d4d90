"""The episode store: round trip, drop / re-record, one writer, and surviving SIGKILL mid-episode."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from policies.dataset import DemoStore, EpisodeInfo, StoreLockedError
from policies.preprocess import pose_to_vec9, sample_points_base

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(HERE))  # the synthetic-demonstration helper beside these tests (importlib mode)
from synthetic_demos import arm_cloud, ee_pose, make_store, record_episode, settings  # noqa: E402


def _info(**kw: object) -> EpisodeInfo:
    base = dict(
        garment="shirt",
        body_model="female_heavy",
        arm_config={"shoulder_rad": 0.1, "elbow_rad": 0.2},
        source="real",
        operator="op7",
    )
    base.update(kw)
    return EpisodeInfo(**base)  # type: ignore[arg-type]


def test_round_trip_keeps_every_field(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    store = DemoStore.create(tmp_path / "demos", settings(num_points=64))
    raw = [arm_cloud(0.3, rng) for _ in range(5)]
    poses = [ee_pose(0.3, t / 4) for t in range(5)]
    with store:
        writer = store.begin_episode(_info())
        for t in range(5):
            writer.add_step(
                points_base=raw[t],
                T_base_tcp=poses[t],
                T_base_target=poses[min(t + 1, 4)],
                t_s=0.5 + t / 15,
                image=np.full((8, 10, 3), t, np.uint8),
            )
        record = writer.end({"dressing_ratio": 0.8, "insertion_success": True})
    reader = DemoStore.open(tmp_path / "demos")
    ep = reader.read_episode(record["id"])
    assert (
        ep.n_steps == 5
        and ep.info == _info()
        and ep.outcome == {"dressing_ratio": 0.8, "insertion_success": True}
    )
    np.testing.assert_array_equal(ep.cloud_base[2], sample_points_base(raw[2], reader.settings.preprocess))
    np.testing.assert_allclose(ep.ee_pose, pose_to_vec9(np.stack(poses)), atol=1e-6)
    np.testing.assert_allclose(ep.action[-1], pose_to_vec9(poses[4]), atol=1e-6)
    np.testing.assert_allclose(ep.timestamp_s, 0.5 + np.arange(5) / 15)
    assert ep.image is not None and ep.image.shape == (5, 8, 10, 3) and ep.image[3].max() == 3
    # settings beside the data: crop box, extrinsics, preprocessing
    assert reader.settings == settings(num_points=64)
    assert reader.verify() == []
    view = reader.concatenated()
    np.testing.assert_array_equal(view["episode_ends"], [5])
    assert view["cloud_base"].shape == (5, 64, 3)


def test_bad_steps_are_refused(tmp_path: Path) -> None:
    store = DemoStore.create(tmp_path / "d", settings())
    w = store.begin_episode(_info())
    w.add_step(
        points_base=arm_cloud(0, np.random.default_rng(1)),
        T_base_tcp=np.eye(4),
        T_base_target=np.eye(4),
        t_s=1.0,
    )
    with pytest.raises(ValueError, match="t_s must increase"):
        w.add_step(points_base=np.zeros((5, 3)), T_base_tcp=np.eye(4), T_base_target=np.eye(4), t_s=1.0)
    with pytest.raises(ValueError, match="image"):
        w.add_step(
            points_base=np.zeros((5, 3)),
            T_base_tcp=np.eye(4),
            T_base_target=np.eye(4),
            t_s=2.0,
            image=np.zeros((4, 4, 3), np.uint8),
        )
    with pytest.raises(ValueError, match="source"):
        _info(source="simulated")
    with pytest.raises(FileExistsError):
        DemoStore.create(tmp_path / "d", settings())


def test_drop_and_re_record(tmp_path: Path) -> None:
    path = make_store(tmp_path / "d", n_episodes=3, n_steps=3, images=False)
    with DemoStore.open(path, mode="a") as store:
        ids = [e["id"] for e in store.episodes]
        hash_before = store.data_hash()
        store.drop_episode(ids[1])
        assert [e["id"] for e in store.episodes] == [ids[0], ids[2]]
        assert not (path / "episodes" / ids[1]).exists()
        assert store.data_hash() != hash_before
        writer = store.begin_episode(_info(), replaces=ids[0])
        writer.add_step(
            points_base=arm_cloud(0, np.random.default_rng(2)),
            T_base_tcp=np.eye(4),
            T_base_target=np.eye(4),
            t_s=0.0,
        )
        new = writer.end({"dressing_ratio": 0.5})
        listed = [e["id"] for e in store.episodes]
        assert ids[0] not in listed and new["id"] in listed and len(listed) == 2
        assert new["id"] not in ids  # ids are never reused
        with pytest.raises(KeyError):
            store.read_episode(ids[0])
    assert len(DemoStore.open(path)) == 2


def test_one_writer_at_a_time(tmp_path: Path) -> None:
    path = make_store(tmp_path / "d", n_episodes=1, n_steps=2, images=False)
    with DemoStore.open(path, mode="a"):
        with pytest.raises(StoreLockedError):
            DemoStore.open(path, mode="a")
        assert len(DemoStore.open(path, mode="r")) == 1  # readers are never blocked
    DemoStore.open(path, mode="a").close()
    with pytest.raises(PermissionError):
        DemoStore.open(path).begin_episode(_info())


def test_a_store_that_fails_to_open_keeps_no_lock(tmp_path: Path) -> None:
    # the lock was taken before the index was read: an index that did not parse left it held by an fd nobody
    # could close, and this process's next open for appending was told another process was writing
    path = make_store(tmp_path / "d", n_episodes=1, n_steps=2, images=False)
    good = (path / "index.json").read_text()
    (path / "index.json").write_text(good[: len(good) // 2])
    with pytest.raises(ValueError):
        DemoStore.open(path, mode="a")
    (path / "index.json").write_text(good)
    DemoStore.open(path, mode="a").close()  # not StoreLockedError


_CHILD = textwrap.dedent(
    """
    import os, sys, time
    import numpy as np
    sys.path[:0] = [{repo!r}, {here!r}]
    from policies.dataset import DemoStore
    from synthetic_demos import record_episode, settings
    mode, path = sys.argv[1], sys.argv[2]
    store = DemoStore.create(path, settings(num_points=64))
    rng = np.random.default_rng(0)
    for _ in range(2):
        record_episode(store, rng, 4, images=True)
    print("HASH", store.data_hash(), flush=True)

    def hang(tag):
        print(tag, flush=True)
        time.sleep(60)

    if mode == "arrays":  # killed between the arrays of the third episode
        import zarr
        real = zarr.Group.create_array
        def create_array(self, *a, **k):
            out = real(self, *a, **k)
            hang("MIDWRITE")
            return out
        zarr.Group.create_array = create_array
    if mode == "index":  # killed with the episode folder renamed in and a temp index written
        real_replace = os.replace
        def replace(src, dst):
            if str(dst).endswith("index.json"):
                hang("MIDWRITE")
            return real_replace(src, dst)
        os.replace = replace
    if mode == "steps":  # killed while the third episode is still being recorded
        writer = store.begin_episode(store_info := __import__("policies.dataset").dataset.EpisodeInfo(
            garment="vest", body_model="male_slim", arm_config={{}}, source="sim", operator="x"))
        for t in range(3):
            writer.add_step(points_base=np.random.rand(300, 3) - 0.5, T_base_tcp=np.eye(4),
                            T_base_target=np.eye(4), t_s=float(t))
        hang("MIDWRITE")
    record_episode(store, rng, 4, images=True)
    print("FINISHED", flush=True)
    """
)


@pytest.mark.parametrize("mode", ["steps", "arrays", "index"])
def test_sigkill_mid_episode_leaves_earlier_episodes_intact(tmp_path: Path, mode: str) -> None:
    script = tmp_path / "child.py"
    script.write_text(_CHILD.format(repo=str(REPO), here=str(HERE)))
    path = tmp_path / "demos"
    proc = subprocess.Popen([sys.executable, str(script), mode, str(path)], stdout=subprocess.PIPE, text=True)
    lines = []
    try:
        for line in proc.stdout:  # type: ignore[union-attr]
            lines.append(line.strip())
            if line.startswith("MIDWRITE"):
                os.kill(proc.pid, signal.SIGKILL)
                break
    finally:
        proc.kill()
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, lines
    hash_line = next(line for line in lines if line.startswith("HASH"))
    assert "FINISHED" not in lines

    reader = DemoStore.open(path)
    assert len(reader) == 2
    assert reader.data_hash() == hash_line.split()[1]
    assert reader.verify() == []  # every array still matches the digest taken when it was written
    for ep in reader.iter_episodes():
        assert ep.n_steps == 4 and ep.image is not None and np.isfinite(ep.cloud_base).all()
    json.loads((path / "index.json").read_text())  # the index itself is whole
    # the kill landed where it was meant to: debris of the third episode is on disk, unlisted
    debris = {
        "steps": [],  # still in memory
        "arrays": list((path / "tmp").iterdir()),  # half-written group
        "index": [p for p in (path / "episodes").iterdir() if p.name == "ep_000002"],  # renamed, not listed
    }[mode]
    assert len(debris) == (0 if mode == "steps" else 1)

    # the next writer sweeps the debris and carries on
    with DemoStore.open(path, mode="a") as store:
        assert not any((path / "tmp").iterdir())
        folders = sorted(p.name for p in (path / "episodes").iterdir() if p.is_dir())
        assert folders == sorted(e["id"] for e in store.episodes)
        record_episode(store, np.random.default_rng(5), 3, images=True)
        assert len(store) == 3
