"""Two gloo CPU processes with half the data each learn the dictionary one process learns on all."""

import os
import socket

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from dlsr_torch.dictionaries import NormalizedKMeans, OnlineDictionaryLearning
from tests.dictionaries._helpers import planted_clusters, soft_codes


def _data():
    x, _ = planted_clusters(k=6, p=8, n=1024, sep=2.0)
    init = x[:6].clone()
    d0 = torch.nn.functional.normalize(x[:5].clone(), dim=1)
    return x, init, d0


def _fit(x_nkm, x_odl_batches, init, d0):
    nkm = NormalizedKMeans(6, init=init, max_iter=20, tol=0.0, batch_size=100).fit(x_nkm)
    odl = OnlineDictionaryLearning(5, dict_init=d0, code_fn=soft_codes).fit(iter(x_odl_batches))
    return nkm.cluster_centers_, odl.components_, odl.A_


def _worker(rank, world, port, out):
    os.environ["MASTER_ADDR"], os.environ["MASTER_PORT"] = "127.0.0.1", str(port)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        torch.set_num_threads(1)
        x, init, d0 = _data()
        # NKM: any split of the data; ODL: each global mini-batch of 64 is split between ranks.
        shard = x[rank::world]
        batches = [b[rank * 32 : (rank + 1) * 32] for b in x.split(64)]
        torch.save(_fit(shard, batches, init, d0), os.path.join(out, f"rank{rank}.pt"))
    finally:
        dist.destroy_process_group()


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.distributed
@pytest.mark.slow  # ~20 s on the shared 2-core machine: two interpreters importing torch
def test_two_processes_equal_one(tmp_path):
    x, init, d0 = _data()
    single = _fit(x, list(x.split(64)), init, d0)
    mp.spawn(_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    for r in range(2):
        got = torch.load(tmp_path / f"rank{r}.pt")
        for a, b in zip(got, single):
            torch.testing.assert_close(a, b, atol=1e-9, rtol=1e-9)
