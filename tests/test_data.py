import json

import pytest
import torch

from gpreps.data import Episode, EpisodeStore
from gpreps.errors import StoreError


def make_episode(i: int) -> Episode:
    return Episode(
        index=i,
        context=torch.tensor([1.0, 2.0]) + i,
        omega=torch.tensor([0.5, 6.0]),
        reward=-float(i),
        outcome={"ball": torch.randn(5, 4, dtype=torch.float64)},
        error=float(i),
        flags={"fell": 0.0},
    )


def test_append_and_reopen(tmp_path):
    store = EpisodeStore(tmp_path)
    eps = [make_episode(i) for i in range(3)]
    for e in eps:
        store.append(e)
    again = EpisodeStore(tmp_path)
    assert len(again) == 3
    for a, b in zip(eps, again):
        assert a.index == b.index and a.reward == b.reward
        torch.testing.assert_close(a.outcome["ball"], b.outcome["ball"])
    lines = (tmp_path / "manifest.jsonl").read_text().splitlines()
    assert [json.loads(x)["index"] for x in lines] == [0, 1, 2]


def test_wrong_index_refused(tmp_path):
    store = EpisodeStore(tmp_path)
    with pytest.raises(StoreError, match="index 1"):
        store.append(make_episode(1))


def test_half_written_tmp_is_set_aside_not_deleted(tmp_path):
    store = EpisodeStore(tmp_path)
    store.append(make_episode(0))
    (tmp_path / ".000001.pt.tmp-123").write_bytes(b"PK\x03\x04 half")
    again = EpisodeStore(tmp_path)
    assert len(again) == 1
    assert (tmp_path / "quarantine" / "000001.pt.tmp-123").exists()


def test_episode_without_manifest_line_is_adopted(tmp_path):
    store = EpisodeStore(tmp_path)
    store.append(make_episode(0))
    store.append(make_episode(1))
    lines = (tmp_path / "manifest.jsonl").read_text().splitlines()
    (tmp_path / "manifest.jsonl").write_text(lines[0] + "\n")  # kill before manifest line 2
    again = EpisodeStore(tmp_path)
    assert len(again) == 2
    assert len((tmp_path / "manifest.jsonl").read_text().splitlines()) == 2


def test_torn_last_manifest_line_is_ignored(tmp_path):
    store = EpisodeStore(tmp_path)
    store.append(make_episode(0))
    with open(tmp_path / "manifest.jsonl", "a") as f:
        f.write('{"index": 1, "fi')
    store = EpisodeStore(tmp_path)
    assert len(store) == 1
    store.append(make_episode(1))  # the torn line was repaired, so this line stands alone
    assert len(EpisodeStore(tmp_path)) == 2


def test_corrupt_episode_raises_naming_file(tmp_path):
    store = EpisodeStore(tmp_path)
    store.append(make_episode(0))
    path = tmp_path / "000000.pt"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(StoreError, match="000000.pt fails its checksum"):
        EpisodeStore(tmp_path)


def test_foreign_file_is_refused_without_executing(tmp_path):
    import pickle

    class Evil:
        def __reduce__(self):
            return (exec, ("raise SystemExit('executed')",))

    (tmp_path / "000000.pt").write_bytes(pickle.dumps(Evil()))
    # Unlisted and unloadable: set aside, never executed.
    store = EpisodeStore(tmp_path)
    assert len(store) == 0
    assert (tmp_path / "quarantine" / "000000.pt").exists()


def test_missing_episode_in_the_middle_raises(tmp_path):
    store = EpisodeStore(tmp_path)
    for i in range(3):
        store.append(make_episode(i))
    (tmp_path / "000001.pt").unlink()
    with pytest.raises(
        StoreError, match="000001.pt is listed.*restore the file.*new run directory"
    ):
        EpisodeStore(tmp_path)


def test_an_episode_cut_from_a_batch_stores_only_its_own_data(tmp_path):
    """torch.save writes a view's whole storage: an episode sliced from a 500-episode batch must
    not carry the other 499 (it did: 5.7 MB per throwing episode)."""
    batch = torch.randn(500, 101, 8, dtype=torch.float64)  # 3.2 MB
    contexts, omegas = torch.randn(500, 2), torch.randn(500, 41)
    ep = Episode(7, contexts[7], omegas[7], -1.0, {"x": batch[7]}, error=1.0)
    store = EpisodeStore(tmp_path)
    store.append(Episode(0, contexts[0], omegas[0], -1.0, {"x": batch[0]}, error=1.0))
    size = (tmp_path / "000000.pt").stat().st_size
    assert size < 20_000, size  # 101 x 8 doubles = 6.5 kB of data, plus the zip container
    torch.testing.assert_close(EpisodeStore(tmp_path).episodes[0].outcome["x"], batch[0])
    assert ep.to_dict()["outcome"]["x"].untyped_storage().nbytes() == 101 * 8 * 8
