"""The eager CPU machinery of admap.modeling.kernels (the fused gather-GEMM itself is tested
through the sparse convs in tests/modeling/lidar/test_sparse_conv.py)."""
import threading

import torch

from admap.modeling import kernels


def test_gather_workspace_is_per_thread_and_grows():
    """The reused gather buffer belongs to one thread (concurrent requests never share it)
    and grows when a wider block needs more room."""
    like = torch.zeros(1)
    small = kernels.workspace(like, 10)
    assert kernels.workspace(like, 10).data_ptr() == small.data_ptr()
    big = kernels.workspace(like, 10_000)
    assert big.numel() == 10_000
    assert kernels.workspace(like, 10).data_ptr() == big.data_ptr()
    other = []
    t = threading.Thread(target=lambda: other.append(kernels.workspace(like, 10).data_ptr()))
    t.start()
    t.join()
    assert other[0] != big.data_ptr()


def test_packed_weight_cache_is_per_module_and_keyed_by_weight_and_scale():
    a, b = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    scale = torch.ones(2)
    cache = kernels.packed_weights(a, a.weight, scale)
    cache["x"] = 1
    assert kernels.packed_weights(a, a.weight, scale) is cache
    assert kernels.packed_weights(b, b.weight, scale) is not cache
    rescaled = kernels.packed_weights(a, a.weight, 2 * scale)
    assert rescaled == {}
    rescaled["y"] = 1
    with torch.no_grad():
        a.weight.mul_(2)
    assert kernels.packed_weights(a, a.weight, 2 * scale) == {}


def test_block_rows_keeps_blocks_near_the_budget():
    assert kernels.block_rows(1) == kernels.GATHER_BLOCK_ELEMENTS
    assert kernels.block_rows(kernels.GATHER_BLOCK_ELEMENTS) == 128
