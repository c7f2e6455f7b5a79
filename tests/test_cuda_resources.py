"""Launch resources of the block-cooperative CUDA kernels, checked without a GPU: Warp compiles them for sm_90
with NVRTC here; the cubin says how many registers a thread needs, Warp's .meta file how much (dynamic) shared
memory a block asks for. A block size whose registers do not fit an SM's 65536, or shared memory above the 48 KB a block gets
without opting in, would fail only at launch on the device ("too many resources requested for launch")."""

import json
import re
import struct

import pytest
import warp as wp

import layered_safety.poisson as P
from layered_safety.kernels import poisson as kp

REGISTERS_PER_SM = 65536
STATIC_SHARED = 48 * 1024


def cubin_resources(path):
    """{kernel symbol: {"registers": n, "shared": bytes}} from an ELF cubin (.nv.info REGCOUNT, .nv.shared.*)."""
    data = open(path, "rb").read()
    shoff = struct.unpack_from("<Q", data, 0x28)[0]
    entsize, count, strndx = struct.unpack_from("<HHH", data, 0x3A)
    secs = [struct.unpack_from("<IIQQQQIIQQ", data, shoff + i * entsize) for i in range(count)]

    def name_at(base, off):
        return data[base + off:data.index(b"\0", base + off)].decode()

    names = [name_at(secs[strndx][4], s[0]) for s in secs]
    symtab = secs[names.index(".symtab")]
    symbols = [name_at(secs[symtab[6]][4], struct.unpack_from("<I", data, symtab[4] + 24 * i)[0])
               for i in range(symtab[5] // 24)]
    out = {}
    for sec, name in zip(secs, names):
        if name.startswith(".nv.shared."):
            out.setdefault(name[len(".nv.shared."):], {})["shared"] = sec[5]
        if not name.startswith(".nv.info"):
            continue
        off, end = sec[4], sec[4] + sec[5]
        while off < end:
            fmt, attr = data[off], data[off + 1]
            if fmt == 0x04:  # attribute with a payload
                size = struct.unpack_from("<H", data, off + 2)[0]
                if attr == 0x2F and size == 8:  # EIATTR_REGCOUNT: (function symbol, registers)
                    sym, regs = struct.unpack_from("<II", data, off + 4)
                    out.setdefault(symbols[sym], {})["registers"] = regs
                off += 4 + size
            elif fmt in (0x02, 0x03):
                off += 4
            else:
                off += 2
    return out


@wp.kernel(module="unique")
def _probe(x: wp.array(dtype=float)):
    x[wp.tid()] = 1.0


def forward_resources(kernel, tmp_path, shared=True):
    try:  # a trivial kernel first: a build that fails for it means no NVRTC here, one that fails for ``kernel`` a bug
        wp.compile_aot_module(_probe.module, arch=90, module_dir=str(tmp_path / "probe"), use_ptx=False)
    except Exception as exc:  # no NVRTC in this Warp build
        pytest.skip(f"cannot compile for sm_90 here: {type(exc).__name__}: {exc}")
    paths = wp.compile_aot_module(kernel.module, arch=90, module_dir=str(tmp_path), use_ptx=False)
    res, smem = {}, {}
    for p in map(str, paths):
        if p.endswith(".cubin"):
            res.update(cubin_resources(p))
            with open(p[:-len(".sm90.cubin")] + ".meta") as fh:  # written beside the cubin
                smem.update(json.load(fh))
    short = kernel.key.split("__locals__")[-1]
    fwd = {k: v for k, v in res.items() if "forward" in k and short in k}
    assert len(fwd) == 1, list(res)
    (symbol, r), = fwd.items()
    r["shared"] = max(r.get("shared", 0), smem.get(symbol + "_smem_bytes", 0))
    assert (r["shared"] > 0 or not shared) and r["registers"] > 0, (symbol, r, smem)
    return r


@pytest.mark.parametrize("sweeps", [1, 2, 3])
def test_tile_smoother_fits_its_block(tmp_path, sweeps):
    r = forward_resources(kp.tile_smoother_kernel(sweeps, P._TILE), tmp_path)
    for block in (P._TILE_BLOCK_DIM, 512):  # the default and the cap of _TILE_BLOCK_DIM = 0
        assert r["registers"] * block <= REGISTERS_PER_SM, (block, r)
    bound = P.tile_shared_bytes(sweeps, P._TILE)  # what the solver's shared-memory gate assumes
    assert r["shared"] <= bound <= P._TILE_SHARED_BYTES, (bound, r)


@pytest.mark.parametrize("nx,ny,levels,block", [(30, 30, 2, P._SLICE_BLOCK_DIM), (32, 32, 6, P._SLICE_BLOCK_DIM),
                                                 (120, 120, 4, 256), (120, 120, 4, 512), (120, 120, 4, 1024)])
def test_block_vcycle_fits_its_block(tmp_path, nx, ny, levels, block):
    """The block V-cycle at the hierarchy's block levels (30 x 30, 32 x 32) and as the whole V-cycle at 120 x 120,
    with each block size it may launch with: its launch bound must reach the compiler (a Warp build that dropped
    ``launch_bounds`` would give the ~255 registers of the unbounded kernel and fail here for 512 and 1024)."""
    r = forward_resources(kp.slice_vcycle_kernel(nx, ny, levels, block), tmp_path)
    assert r["registers"] * block <= REGISTERS_PER_SM, (block, r)
    assert r["shared"] <= STATIC_SHARED, r


def test_kernels_with_a_rare_heavy_path_keep_to_their_register_cap(tmp_path):
    """The kernels built with ``cuda_max_registers=kernels.poisson.CAPPED_REGISTERS`` (see there: without the cap
    each takes 69-108 registers, and is up to twice as slow on a large grid) get it from the compiler (one compile
    of the module for all of them)."""
    try:
        paths = wp.compile_aot_module(kp.residual_norms_cells.module, arch=90, module_dir=str(tmp_path),
                                      use_ptx=False)
    except Exception as exc:  # no NVRTC in this Warp build
        pytest.skip(f"cannot compile for sm_90 here: {type(exc).__name__}: {exc}")
    res = {}
    for p in map(str, paths):
        if p.endswith(".cubin"):
            res.update(cubin_resources(p))
    for name in ("residual_norms_cells", "pack_block_level", "assemble_rhs", "measure_regions_cells"):
        regs = [v["registers"] for k, v in res.items() if re.fullmatch(rf"_*{name}_[0-9a-f]+_cuda_kernel_forward", k)]
        assert len(regs) == 1 and 0 < regs[0] <= kp.CAPPED_REGISTERS, (name, regs)
    # the kernels of modules of their own: the tiled arms (ARMS_TILED_REGISTERS) and the capped twins
    for kernel, cap in ((kp.coarse_arms_tiled, kp.ARMS_TILED_REGISTERS), (kp.coarse_arms_capped, kp.CAPPED_REGISTERS),
                        (kp.coarse_arms_split_capped, kp.CAPPED_REGISTERS)):
        own = tmp_path / kernel.module.name
        regs = [v["registers"] for p in wp.compile_aot_module(kernel.module, arch=90, module_dir=str(own),
                                                               use_ptx=False) if str(p).endswith(".cubin")
                for k, v in cubin_resources(str(p)).items() if k.endswith("_cuda_kernel_forward")]
        assert len(regs) == 1 and 0 < regs[0] <= cap, (kernel.key, regs)


@pytest.mark.parametrize("tile", [P._PACKED_TILES["cuda"], P._PACKED_TILE_SMALL["cuda"], 12])
@pytest.mark.parametrize("sweeps", [1, 2])
def test_packed_tiles_fit_their_block(tmp_path, sweeps, tile):
    """The packed tiles (the default on CUDA's large levels, tiles of ``_PACKED_TILES``, and on coarse levels with
    few blocks of those ``_PACKED_TILE_SMALL`` and the sides below it that divide a level: 12 at 120 x 120): up to
    2 sweeps a step fit 48 KB of static shared memory (``packed_tile_fits``), under the 64-register cap, with
    ``_PACKED_TILE_BLOCK_DIM`` threads; the build itself fails beyond (the solver then keeps the per-cell launches)."""
    assert kp.packed_tile_fits(sweeps, tile, P._PACKED_TILE_BLOCK_DIM)
    r = forward_resources(kp.packed_tile_kernel(sweeps, tile), tmp_path)
    assert r["registers"] <= kp.CAPPED_REGISTERS and r["shared"] <= STATIC_SHARED, r
    assert r["shared"] >= 24 * kp.packed_tile_cells(sweeps, tile)


def test_block_vcycle_in_shared_memory_fits_its_block(tmp_path):
    """The default block V-cycle (u and b of its levels in shared memory, ``_BLOCK_SHARED``) at the bench's block
    levels (30 x 30 and 32 x 32 down) and the largest that ``block_shared_fits`` admits at 1024 threads: within
    48 KB of static shared memory beside Warp's own."""
    assert P._BLOCK_SHARED
    for nx, levels in ((30, 3), (32, 4), (44, 4)):
        assert kp.block_shared_fits(nx, nx, levels, P._SLICE_BLOCK_DIM)
        r = forward_resources(kp.slice_vcycle_kernel(nx, nx, levels, P._SLICE_BLOCK_DIM, True), tmp_path)
        assert 16 * sum((nx >> lev) ** 2 for lev in range(levels)) <= r["shared"] <= STATIC_SHARED, r
    assert not kp.block_shared_fits(48, 48, 4, P._SLICE_BLOCK_DIM)


@pytest.mark.parametrize("regions", [False, True])
def test_coarse_tiles_fit_their_block(tmp_path, regions):
    """The coarse tiles (the default on CUDA, 3 levels; with the region statistics, ``_REGIONS_IN_TILES``, the default
    since 2026-12-22): their region in static shared memory within 48 KB, and their registers within their cap
    (``_COARSE_TILE_REGISTERS``, 80; uncapped 96 with the statistics and 80 without, 2026-12-22) and, for
    ``_COARSE_TILE_BLOCK_DIM`` threads, within an SM's 65536."""
    r = forward_resources(kp.coarse_tiles_kernel(3, P._COARSE_TILE_REGISTERS, regions), tmp_path)
    assert 4 * kp.coarse_tiles_cells(3) <= r["shared"] <= STATIC_SHARED, r
    assert r["registers"] <= (P._COARSE_TILE_REGISTERS or 255), r
    assert r["registers"] * P._COARSE_TILE_BLOCK_DIM <= REGISTERS_PER_SM, r


def test_mapping_tiles_fit_their_block(tmp_path):
    """The mapping's update by tiles (``mapping._TILED_CONVOLUTION``, CUDA's default since 2026-12-22) at the default
    radius: its region in static shared memory within 48 KB, its registers for ``_TILED_BLOCK_DIM`` threads within
    an SM's 65536."""
    import layered_safety.mapping as M
    from layered_safety import MapConfig
    from layered_safety.kernels import mapping as km

    radius = MapConfig().kernel_radius
    r = forward_resources(km.update_cells_tiled_kernel(radius), tmp_path)
    assert 4 * km.update_cells_tiled_cells(radius) <= r["shared"] <= STATIC_SHARED, r
    assert r["registers"] * M._TILED_BLOCK_DIM <= REGISTERS_PER_SM, r


@pytest.mark.parametrize("name", ["poisson", "field", "mapping"])
def test_kernel_modules_build_for_sm90(tmp_path, name):
    """Each kernels module as a whole (its CPU row kernels' C++ snippets included, which Warp builds for the device
    with the rest of the module) compiles for sm_90 with NVRTC: CI has no GPU, and a snippet that only the CPU's
    compiler accepts would break every CUDA launch of the module; and the cubin holds the module's kernels."""
    import importlib

    module = importlib.import_module(f"layered_safety.kernels.{name}")
    kernels = [v for v in vars(module).values() if isinstance(v, wp.Kernel) and v.module.name == module.__name__]
    assert kernels
    out = [str(p) for p in wp.compile_aot_module(kernels[0].module, arch=90, module_dir=str(tmp_path), use_ptx=False)]
    cubins = [p for p in out if p.endswith(".cubin")]
    assert len(cubins) == 1
    symbols = cubin_resources(cubins[0])
    for kernel in kernels:
        assert any(s.startswith(kernel.get_mangled_name()) for s in symbols), kernel.key
