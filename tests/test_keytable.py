import torch

from omnimap_core.keytable import KeyTable, pack_keys, unique_keys, unpack_keys


def test_pack_roundtrip_covers_negative_and_large_keys():
    keys = torch.tensor([[0, 0, 0], [-1, 2, -3], [2**20 - 1, -(2**20), 7]])
    assert torch.equal(unpack_keys(pack_keys(keys)), keys)
    assert len(torch.unique(pack_keys(keys))) == 3


def test_insert_and_find_against_a_python_dict():
    g = torch.Generator().manual_seed(0)
    table, reference = KeyTable(), {}
    for _ in range(5):
        batch = unique_keys(torch.randint(-50, 50, (300, 3), generator=g))
        rows, n_new = table.insert(batch)
        expected_new = sum(tuple(k) not in reference for k in batch.tolist())
        for k, r in zip(batch.tolist(), rows.tolist()):
            assert reference.setdefault(tuple(k), r) == r  # rows never move
        assert n_new == expected_new
    probe = torch.randint(-60, 60, (500, 3), generator=g)
    found = table.find(probe)
    assert found.tolist() == [reference.get(tuple(k), -1) for k in probe.tolist()]
    assert len(table) == len(reference)
