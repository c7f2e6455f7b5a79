"""C++ shared by the CPU's row loops inside Warp kernels (``wp.func_native``).

Warp's array indexing accepts negative indices (every index of every access is tested and wrapped, then multiplied
by its stride), which on the CPU costs more than a cell's arithmetic; the solver's and the lifting's hot row loops
walk raw row pointers instead. Each snippet does the operations of the Warp function named in its docstring, in
the same order, so the results are the same bits (tested against them).
"""

SLICE_ROWS = """
    // Rows of slice (w, k) through the arrays' strides (the slice views of cpu_threads shards included); the last
    // axis must be contiguous (every level array is). slice_of(a): the slice's first byte; row_of(a, y): row y's.
    auto slice_of = [&](const auto& a) {
        return (char*)a.data + size_t(w) * a.strides[0] + size_t(k) * a.strides[1];
    };
    auto row_of = [&](const auto& a, int y) { return slice_of(a) + size_t(y) * a.strides[2]; };
"""
"""Prelude of a snippet that takes ``w`` and ``k``: the lambdas ``slice_of`` and ``row_of`` (byte pointers)."""
