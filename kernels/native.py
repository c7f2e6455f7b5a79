"""C++ shared by the CPU's row loops inside Warp kernels (``wp.func_native``).

Warp's array indexing accepts negative indices (every index of every access is tested and wrapped, then multiplied
by its stride), which on the CPU costs more than a cell's arithmetic; the solver's and the lifting's hot row loops
walk raw row pointers instead. Each snippet does the operations of the Warp function named in its docstring, in
the same order, so the results are the same bits (tested against them).
"""

SLICE_ROWS = """
    // Rows of world w through the arrays' strides (the slice views of cpu_threads shards included); the last axis
    // must be contiguous (every level array is). row_at(a, kk, y): row y of slice kk's first byte; slice_of(a) and
    // row_of(a, y): slice k's first byte and its row y's.
    auto row_at = [&](const auto& a, int kk, int y) {
        return (char*)a.data + size_t(w) * a.strides[0] + size_t(kk) * a.strides[1] + size_t(y) * a.strides[2];
    };
    auto slice_of = [&](const auto& a) { return row_at(a, k, 0); };
    auto row_of = [&](const auto& a, int y) { return row_at(a, k, y); };
"""
"""Prelude of a snippet that takes ``w`` and ``k``: the lambdas ``row_at``, ``slice_of`` and ``row_of`` (byte
pointers)."""
