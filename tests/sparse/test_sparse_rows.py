"""Row gather / scatter kernels of the CPU convolution and huge-page outputs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trellis2.sparse.backends import _rows
from trellis2.sparse.backends._rows import RowGather, RowScatter, new_rows


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16, torch.float16])
def test_gather_reads_rows_and_zeros_for_missing(dtype):
    g = torch.Generator().manual_seed(0)
    src = torch.randn(50, 7, generator=g).to(dtype)
    idx = torch.randint(0, 51, (300,), generator=g)  # 50 = missing
    idx[::7] = 50
    dest = torch.full((400, 7), 3.0, dtype=dtype)
    gather = RowGather(src, idx, dest)
    got = gather.gather(10, 200)
    padded = torch.cat([src, torch.zeros(1, 7, dtype=dtype)])
    assert torch.equal(got, padded[idx[10:210]])
    assert torch.equal(dest[200:], torch.full((200, 7), 3.0, dtype=dtype))  # nothing past the rows written


def test_prefetching_gather_equals_the_plain_loop():
    # long index runs, so prefetches ahead of the copy happen and run off the end of the index
    g = torch.Generator().manual_seed(1)
    src = torch.randn(1000, 64, generator=g).numpy()
    idx = torch.randint(0, 1001, (5000,), generator=g).numpy()
    a = np.empty((5000, 64), np.float32)
    b = np.empty((5000, 64), np.float32)
    _rows._gather_plain(src, idx, a)
    _rows._gather_prefetch(src, idx, b)
    assert np.array_equal(a, b)
    assert _rows._gather is _rows._gather_prefetch  # this Numba compiles the intrinsic


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_scatter_writes_only_the_given_rows(dtype):
    values = torch.arange(40, dtype=torch.float32).view(10, 4).to(dtype)
    out = torch.full((30, 4), -1.0, dtype=dtype)
    index = torch.tensor([3, 29, 0, 7, 12, 5, 6, 20, 21, 22, 1, 2])
    RowScatter(index, out).scatter(values, 2, 5)  # out[index[2:7]] = values[:5]
    expect = torch.full((30, 4), -1.0, dtype=dtype)
    expect[index[2:7]] = values[:5]
    assert torch.equal(out, expect)


def test_row_copies_reject_mismatched_tensors():
    with pytest.raises(ValueError, match="width and dtype"):
        RowGather(torch.zeros(4, 3), torch.zeros(2, dtype=torch.long), torch.zeros(2, 4))
    with pytest.raises(ValueError, match="width and dtype"):
        RowScatter(torch.zeros(2, dtype=torch.long), torch.zeros(4, 3, dtype=torch.float64)).scatter(torch.zeros(2, 3), 0, 2)
    with pytest.raises(ValueError, match="contiguous"):
        RowGather(torch.zeros(3, 4).t(), torch.zeros(2, dtype=torch.long), torch.zeros(2, 3))


@pytest.mark.parametrize("n", [0, 3, 70_000])  # 70 000 × 64 fp32 rows = 17 MB: the huge-page hint applies
def test_new_rows_is_a_writable_tensor_like_the_template(n):
    like = torch.zeros(2, 2, dtype=torch.bfloat16)
    out = new_rows(n, 64, like)
    assert out.shape == (n, 64) and out.dtype == torch.bfloat16 and out.is_contiguous()
    out.fill_(1.5)
    assert bool((out == 1.5).all())
