"""Occupancy mapping: point clouds to the estimated occupancy map M_hat (paper section "Occupancy Mapping").

:class:`OccupancyMapper` owns the per-world state (confidence Gamma, previous estimate M_hat, window
origin, last timestamp) on one Warp device and runs the pipeline

    pre-filter -> M0 (projection) -> M_bar = K * M0 -> Gamma (exact ODE step) -> M_hat (hysteresis)

as a fixed sequence of three kernel launches over every world at once (pre-filter + M0 as frame stamps;
M0 + the x pass of the convolution; the y pass + confidence + hysteresis). On CUDA the sequence is
captured once as a graph and replayed; the per-frame inputs (points, poses, time step, point counts)
reach fixed device buffers through pinned staging buffers with one asynchronous copy for the points
and one for every other per-frame value, so nothing in the hot path waits for the device or branches
on device values. Gamma and M_hat live in two buffers each that swap roles every frame (no copies), and
M0 is a per-cell frame stamp, so no grid is cleared per frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from layered_safety.kernels import mapping as kmap

from ._device import resolve_device
from .config import MapConfig
from .errors import InputShapeError, PointCloudError, TimestampError

_METHOD_IDS = {"custom": 0, "standard": 1, "naive": 2}

_FUSED_CONVOLUTION = {"cuda": True, "cpu": False}
"""By device kind: M_bar's two passes and the confidence update in one launch (``kernels.mapping.update_cells_stamped``:
each cell sums its rows' x passes from the frame stamps itself, (2r + 1)^2 loads a cell) instead of two
(``convolve_rows_stamped``, then ``update_cells``: 2 (2r + 1)). The same maps, bit for bit; the GPU saves a
launch, the CPU's one thread would pay for the loads."""
_TILED_BLOCK_DIM = 256
"""Threads a block of the update by tiles (``_TILED_CONVOLUTION``): one a cell of its 16 x 16 tile."""
_TILED_CONVOLUTION = {"cuda": True, "cpu": False}
"""By device kind: the fused update by tiles (``kernels.mapping.update_cells_tiled_kernel``: a block a 16 x 16 tile, its
region's M0 and rows' x pass in shared memory, 2 (2r + 1) shared reads a cell instead of ``update_cells_stamped``'s
(2r + 1)^2 stamp loads; the same maps bit for bit, tested). The default on CUDA since 2026-12-22 (H100, frame graph
of the whole pipeline against ``update_cells_stamped`` in one run: 0.885 against 0.897 / 0.898 ms at 120 x 120 x 18,
2.714 / 2.715 against 2.724 / 2.725 ms at 256 x 256 x 32, 13.14 against 13.16 / 13.17 ms at 512 x 512 x 64; the
stamped kernel took 33 us at 512 x 512 and 15.5 us at 120 x 120 in an H200 profile). Off on the CPU (not measured
there: Warp runs a tile kernel's block as one thread)."""


def confidence_model(cfg: MapConfig) -> kmap.ConfidenceModel:
    """The confidence update's parameters of ``cfg`` as the kernels take them (``kernels.mapping.ConfidenceModel``)."""
    m = kmap.ConfidenceModel()
    m.method = _METHOD_IDS[cfg.method]
    m.sigma = cfg.evidence_threshold
    m.beta_plus, m.beta_minus, m.gamma0 = cfg.beta_plus, cfg.beta_minus, cfg.gamma0
    m.tau_high, m.tau_low, m.standard_threshold = cfg.tau_high, cfg.tau_low, cfg.standard_threshold
    return m


def gaussian_kernel_1d(radius: int, sigma: float) -> np.ndarray:
    """The 1D factor g of the separable, unnormalised kernel K(dx, dy) = g(dx) g(dy), with g(0) = 1."""
    d = np.arange(-radius, radius + 1, dtype=np.float64)
    return np.exp(-0.5 * (d / sigma) ** 2).astype(np.float32)


def sensor_transform(sensor_pose) -> np.ndarray:
    """World-from-sensor 4 x 4 transform from (x, y, z, yaw) or a 4 x 4 matrix (float64)."""
    pose = np.asarray(sensor_pose, dtype=np.float64)
    if pose.shape == (4, 4):
        if not np.all(np.isfinite(pose)):
            raise InputShapeError(f"sensor_pose: the 4 x 4 transform must be finite, got {pose.tolist()}")
        if not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
            raise InputShapeError(f"sensor_pose: the last row of a 4 x 4 transform must be [0, 0, 0, 1], got {pose[3]}")
        rot = pose[:3, :3]
        if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-4):
            raise InputShapeError("sensor_pose: the rotation block of the 4 x 4 transform is not orthonormal")
        return pose.copy()
    if pose.shape == (4,):
        if not np.all(np.isfinite(pose)):
            raise InputShapeError(f"sensor_pose: (x, y, z, yaw) must be finite, got {pose.tolist()}")
        x, y, z, yaw = pose
        c, s = math.cos(yaw), math.sin(yaw)
        return np.array([[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, z], [0.0, 0.0, 0.0, 1.0]])
    raise InputShapeError(f"sensor_pose: expected (x, y, z, yaw) or a 4 x 4 transform, got shape {pose.shape}")


def _robot_pose(robot_pose, world_from_sensor: np.ndarray) -> np.ndarray:
    if robot_pose is None:
        yaw = math.atan2(world_from_sensor[1, 0], world_from_sensor[0, 0])
        return np.array([world_from_sensor[0, 3], world_from_sensor[1, 3], yaw])
    pose = np.asarray(robot_pose, dtype=np.float64)
    if pose.shape != (3,) or not np.all(np.isfinite(pose)):
        raise InputShapeError(f"robot_pose: expected a finite (x, y, yaw), got {robot_pose!r}")
    return pose


@dataclass
class OccupancyMap:
    """The map of one world after an update.

    The grids are Warp arrays of shape (ny, nx) indexed [iy, ix] (like a ROS OccupancyGrid) that view
    the mapper's buffers: they stay valid until the next update. On the CPU ``.numpy()`` shares their memory,
    so use ``.numpy().copy()`` to keep a frame.
    Cell [iy, ix] has its centre at ``origin + ((ix + 1/2) resolution, (iy + 1/2) resolution)``.
    """

    point_map: wp.array
    """M0: 1 where the frame put at least one point, else 0."""
    convolved: wp.array
    """M_bar = K * M0."""
    confidence: wp.array
    """Gamma in [0, 1]."""
    occupancy: wp.array
    """M_hat: 1 occupied, 0 free."""
    origin: tuple[float, float]
    """World (x, y) of the lower-left corner of cell [0, 0], metres."""
    origin_cells: tuple[int, int]
    """The same corner as integer cell indices of the world lattice: origin = origin_cells * resolution."""
    resolution: float
    t: float
    """Timestamp of the last frame integrated into the map, seconds."""
    num_points: int
    """Points received in this frame (before filtering)."""
    held: bool
    """True when the frame was an empty cloud under ``empty_cloud="hold"``: Gamma, M_hat, ``t`` and the window
    were left as they were (``point_map`` and ``convolved`` show the empty frame)."""
    _kept: wp.array = None
    _world: int = 0

    @property
    def num_kept(self) -> int:
        """Points that passed the pre-filter in this frame (reads back from the device)."""
        return int(self._kept.numpy()[self._world].sum())

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.occupancy.shape)

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """World x (nx,) and y (ny,) of the cell centres."""
        ny, nx = self.shape
        xs = self.origin[0] + (np.arange(nx) + 0.5) * self.resolution
        ys = self.origin[1] + (np.arange(ny) + 0.5) * self.resolution
        return xs, ys


@dataclass
class _PendingFrame:
    """A validated frame whose inputs are staged on the device (see ``OccupancyMapper._prepare``)."""

    counts: np.ndarray
    held: np.ndarray
    times: np.ndarray
    new_origin: np.ndarray
    frame: int


class OccupancyMapper:
    """Point clouds to occupancy maps for ``nworld`` robots or simulated worlds at once.

    Args:
        config: mapping parameters.
        device: Warp device for every buffer and launch (None: Warp's current device).
        nworld: number of worlds processed per launch (1 for one robot).
        use_graph: capture the kernel sequence as a CUDA graph (None: on CUDA devices only).
    """

    def __init__(self, config: MapConfig | None = None, device=None, nworld: int = 1, use_graph: bool | None = None):
        self.config = config if config is not None else MapConfig()
        self.device = resolve_device(device)
        if int(nworld) != nworld or nworld < 1:
            raise InputShapeError(f"nworld must be a positive integer, got {nworld!r}")
        self.nworld = int(nworld)
        self.use_graph = self.device.is_cuda if use_graph is None else bool(use_graph and self.device.is_cuda)
        cfg, dev, n = self.config, self.device, self.nworld
        shape = (n, cfg.ny, cfg.nx)
        self._weights = wp.array(gaussian_kernel_1d(cfg.kernel_radius, cfg.kernel_sigma), dtype=float, device=dev)
        self._model = confidence_model(cfg)
        self._tiled = None  # (kernel, tiles, scratch) of the update by tiles (_TILED_CONVOLUTION)
        if _TILED_CONVOLUTION["cuda" if dev.is_cuda else "cpu"]:
            tiles = -(-cfg.ny // kmap.MAP_TILE) * -(-cfg.nx // kmap.MAP_TILE)
            words = 1 if dev.is_cuda else kmap.update_cells_tiled_cells(cfg.kernel_radius)  # the CPU's region
            self._tiled = (kmap.update_cells_tiled_kernel(cfg.kernel_radius), tiles,
                           wp.zeros(words, dtype=float, device=dev))
        self._stamp = wp.full(shape, -1, dtype=int, device=dev)
        self._point_map = wp.zeros(shape, dtype=float, device=dev)
        self._rows = wp.zeros(shape, dtype=float, device=dev)
        self._convolved = wp.zeros(shape, dtype=float, device=dev)
        # Two buffers each: a frame reads [cur] and writes [1 - cur], then cur flips.
        self._gammas = (wp.full(shape, cfg.gamma0, dtype=float, device=dev), wp.full(shape, cfg.gamma0, dtype=float, device=dev))
        self._occupancies = (wp.zeros(shape, dtype=float, device=dev), wp.zeros(shape, dtype=float, device=dev))
        self._cur = 0
        self._frame = 0
        self._views = {}
        self._alloc_frame_params()
        self._capacity = 0
        self._points = None
        self._points_host = None
        self._points_host_np = None
        self._launch_points = 0
        self._captured_by_owner = False  # set by a PerceptionPipeline that captures _launch in its own graph
        self._graphs = [None, None]
        self._copy_done = None
        self._ensure_capacity(1024)
        # Host-side state per world.
        self._origin_cells = np.zeros((n, 2), dtype=np.int64)
        self._t_prev = np.full(n, -np.inf)
        self._has_prev = np.zeros(n, dtype=bool)

    def _alloc_frame_params(self) -> None:
        """One device block holds every small per-frame input (and the kept-point counters, cleared by the
        same upload), so a frame needs one host-to-device copy for them, from a pinned host block."""
        n, dev = self.nworld, self.device
        # (name, Warp type, NumPy type, NumPy tail shape, elements per world)
        fields = [("count", int, np.int32, (), 1), ("sensor_to_map", wp.mat44, np.float32, (4, 4), 1),
                  ("robot_pose_map", wp.vec3, np.float32, (3,), 1), ("shift", wp.vec2i, np.int32, (2,), 1),
                  ("reset", int, np.int32, (), 1), ("dt", float, np.float32, (), 1),
                  ("frame_stamp", int, np.int32, (), 1), ("kept", int, np.int32, (kmap.KEPT_LANES,), kmap.KEPT_LANES)]
        offsets, off = [], 0
        for _, wtype, _, _, per in fields:
            offsets.append(off)
            off += -(-n * per * wp.types.type_size_in_bytes(wtype) // 256) * 256
        self._params_dev = wp.zeros(off, dtype=wp.uint8, device=dev)
        if dev.is_cuda:
            self._params_host = wp.zeros(off, dtype=wp.uint8, device="cpu", pinned=True)
        else:
            self._params_host = self._params_dev  # the CPU reads the host block directly
        host_bytes = self._params_host.numpy()
        self._param_np = {}
        for (name, wtype, np_type, tail, per), o in zip(fields, offsets):
            size = n * per * wp.types.type_size_in_bytes(wtype)
            shape = (n,) if per == 1 else (n, per)
            setattr(self, "_" + name, wp.array(ptr=self._params_dev.ptr + o, dtype=wtype, shape=shape, device=dev,
                                               capacity=size))
            self._param_np[name] = host_bytes[o:o + size].view(np_type).reshape((n, *tail))

    # ------------------------------------------------------------------ public API
    def update(self, points, sensor_pose, t: float, robot_pose=None) -> OccupancyMap:
        """Integrate one point cloud into the map of a single robot (``nworld == 1``).

        Args:
            points: (N, 3) float32/float64 NumPy or Warp array, metres, sensor frame. Non-finite points
                are dropped; N = 0 follows ``MapConfig.empty_cloud``.
            sensor_pose: (x, y, z, yaw) of the sensor in the world, or a 4 x 4 world-from-sensor transform.
            t: timestamp, seconds; must exceed the previous frame's.
            robot_pose: (x, y, yaw) of the robot for the self filter and the window centre (default: the
                sensor pose projected to the ground).

        Returns:
            The updated :class:`OccupancyMap`. A rejected frame raises and leaves the map as it was.
        """
        if self.nworld != 1:
            raise InputShapeError(f"update() serves one world; this mapper has nworld={self.nworld}: use update_batch()")
        return self.update_batch([points], [sensor_pose], t, None if robot_pose is None else [robot_pose])[0]

    def update_batch(self, points, sensor_poses, t, robot_poses=None) -> list[OccupancyMap]:
        """Integrate one point cloud per world in one launch.

        Args:
            points: a sequence of ``nworld`` (N_w, 3) arrays, or one (nworld, N, 3) array.
            sensor_poses: ``nworld`` sensor poses ((x, y, z, yaw) or 4 x 4 each).
            t: one timestamp for all worlds, or ``nworld`` of them, seconds.
            robot_poses: None, or ``nworld`` robot poses (x, y, yaw).
        """
        pending = self._prepare(points, sensor_poses, t, robot_poses)
        self._run()
        return self._commit(pending)

    def _prepare(self, points, sensor_poses, t, robot_poses=None) -> "_PendingFrame":
        """Validate one frame and stage its inputs on the device; nothing of the map changes yet.

        Raises on bad input before anything is written, so a rejected frame leaves the map as it was.
        """
        n, cfg = self.nworld, self.config
        clouds = self._validate_points(points)
        if len(sensor_poses) != n:
            raise InputShapeError(f"sensor_poses: expected {n} poses, got {len(sensor_poses)}")
        if robot_poses is not None and len(robot_poses) != n:
            raise InputShapeError(f"robot_poses: expected {n} poses, got {len(robot_poses)}")
        times = np.broadcast_to(np.asarray(t, dtype=np.float64), (n,)).copy()
        if not np.all(np.isfinite(times)):
            raise TimestampError(f"t must be finite seconds, got {t!r}")
        back = self._has_prev & (times <= self._t_prev)
        if np.any(back):
            w = int(np.argmax(back))
            raise TimestampError(
                f"t must advance past the previous frame: world {w} got t={times[w]!r} after t={self._t_prev[w]!r}")
        counts = np.array([len(c) for c in clouds], dtype=np.int64)
        empty = counts == 0
        if np.any(empty) and cfg.empty_cloud == "raise":
            raise PointCloudError(f"points: empty cloud for world(s) {np.flatnonzero(empty).tolist()} "
                                  "(MapConfig.empty_cloud='raise')")
        held = empty & (cfg.empty_cloud == "hold") & self._has_prev
        tfs = [sensor_transform(p) for p in sensor_poses]
        poses = [_robot_pose(None if robot_poses is None else robot_poses[w], tfs[w]) for w in range(n)]

        # Everything is validated: from here on the frame is accepted.
        res = cfg.resolution
        new_origin = self._origin_cells.copy()
        shift = np.zeros((n, 2), dtype=np.int32)
        dt = np.zeros(n, dtype=np.float32)
        reset = np.where(held, int(kmap.HOLD), (~self._has_prev).astype(np.int32)).astype(np.int32)
        sensor_to_map = np.zeros((n, 4, 4), dtype=np.float32)
        robot_map = np.zeros((n, 3), dtype=np.float32)
        for w in range(n):
            if not held[w]:
                x, y = poses[w][0], poses[w][1]
                new_origin[w] = (math.floor(x / res) - cfg.nx // 2, math.floor(y / res) - cfg.ny // 2)
                if self._has_prev[w]:
                    shift[w] = new_origin[w] - self._origin_cells[w]
                    dt[w] = times[w] - self._t_prev[w]
                else:
                    dt[w] = cfg.first_dt
            ox, oy = new_origin[w] * res
            to_map = tfs[w].copy()
            to_map[0, 3] -= ox
            to_map[1, 3] -= oy
            sensor_to_map[w] = to_map
            robot_map[w] = (poses[w][0] - ox, poses[w][1] - oy, poses[w][2])
        counts_dev = np.where(held, 0, counts)
        frame = self._frame + 1
        if frame >= 1 << 30:  # the stamps wrap: clear them so that no old stamp can match a new one
            self._stamp.fill_(-1)
            frame = 0
        # Every staged frame gets a stamp of its own, committed or not: a frame whose kernels ran but that a
        # later stage rejected must not leave stamps that the next frame would read as its own points.
        self._frame = frame
        if self._copy_done is not None:
            wp.synchronize_event(self._copy_done)  # the pinned blocks may still be on their way to the device
        self._upload_points(clouds, counts_dev)
        prm = self._param_np
        prm["count"][:] = counts_dev
        prm["sensor_to_map"][:] = sensor_to_map
        prm["robot_pose_map"][:] = robot_map
        prm["shift"][:] = shift
        prm["reset"][:] = reset
        prm["dt"][:] = dt
        prm["frame_stamp"][:] = frame
        prm["kept"][:] = 0
        if self.device.is_cuda:
            wp.copy(self._params_dev, self._params_host)
            if self._copy_done is None:
                self._copy_done = wp.Event(self.device)
            self.device.stream.record_event(self._copy_done)
        return _PendingFrame(counts, held, times, new_origin, frame)

    def _commit(self, pending: "_PendingFrame") -> list[OccupancyMap]:
        """Accept a frame whose kernels were launched: advance the host-side state and return the views."""
        accepted = ~pending.held
        self._cur = 1 - self._cur
        self._origin_cells = pending.new_origin
        self._t_prev = np.where(accepted, pending.times, self._t_prev)
        self._has_prev |= accepted
        return [self._map_view(w, int(pending.counts[w]), bool(pending.held[w])) for w in range(self.nworld)]

    def reset(self) -> None:
        """Forget all evidence: the next frame starts again from Gamma_0 and a free map."""
        self._has_prev[:] = False
        self._t_prev[:] = -np.inf
        self._gammas[self._cur].fill_(self.config.gamma0)
        self._occupancies[self._cur].zero_()

    @property
    def origin_cells(self) -> np.ndarray:
        """(nworld, 2) int64 lower-left cell indices of each world's window on the world lattice."""
        return self._origin_cells.copy()

    # ------------------------------------------------------------------ internals
    def _validate_points(self, points) -> list:
        n, cap = self.nworld, self.config.max_points
        if isinstance(points, (np.ndarray, wp.array)) and len(points.shape) == 3:
            clouds = [points[w] for w in range(points.shape[0])]
        else:
            clouds = list(points)
        if len(clouds) != n:
            raise PointCloudError(f"points: expected one cloud per world ({n}), got {len(clouds)}")
        out = []
        for w, cloud in enumerate(clouds):
            if isinstance(cloud, wp.array):
                if cloud.dtype == wp.vec3 and cloud.ndim == 1:
                    pass
                elif cloud.dtype == wp.float32 and cloud.ndim == 2 and cloud.shape[1] == 3:
                    cloud = cloud.view(wp.vec3) if cloud.is_contiguous else wp.clone(cloud).view(wp.vec3)
                    cloud = cloud.reshape(-1)
                else:
                    raise PointCloudError(f"points[{w}]: a Warp cloud must be (N,) vec3 or (N, 3) float32, "
                                          f"got shape {cloud.shape} dtype {cloud.dtype}")
                if not cloud.is_contiguous:
                    cloud = wp.clone(cloud)
            else:
                arr = np.asarray(cloud)
                if arr.dtype not in (np.float32, np.float64):
                    raise PointCloudError(f"points[{w}]: expected float32 or float64, got dtype {arr.dtype}")
                if arr.ndim != 2 or arr.shape[1] != 3:
                    if arr.size == 0:
                        arr = arr.reshape(0, 3)
                    else:
                        raise PointCloudError(f"points[{w}]: expected shape (N, 3), got {arr.shape}")
                cloud = np.ascontiguousarray(arr, dtype=np.float32)
            if len(cloud) > cap:
                raise PointCloudError(f"points[{w}]: {len(cloud)} points exceed MapConfig.max_points={cap}")
            out.append(cloud)
        return out

    def _ensure_capacity(self, needed: int) -> None:
        if needed <= self._capacity:
            return
        cap = max(1024, 1 << int(math.ceil(math.log2(max(needed, 1)))))
        if self._copy_done is not None:
            wp.synchronize_event(self._copy_done)
        self._points = wp.zeros((self.nworld, cap), dtype=wp.vec3, device=self.device)
        if self.device.is_cuda:
            self._points_host = wp.zeros((self.nworld, cap), dtype=wp.vec3, device="cpu", pinned=True)
        else:
            self._points_host = self._points
        self._points_host_np = self._points_host.numpy()  # (nworld, cap, 3) float32 view, no copy
        self._capacity = cap
        self._graphs = [None, None]  # the captured graphs refer to the old buffer

    def _upload_points(self, clouds, counts) -> None:
        self._ensure_capacity(int(counts.max(initial=0)))
        cap = self._capacity
        for w, cloud in enumerate(clouds):
            k = int(counts[w])
            if k == 0:
                continue
            if isinstance(cloud, wp.array):
                wp.copy(self._points, cloud, dest_offset=w * cap, src_offset=0, count=k)
            else:
                self._points_host_np[w, :k] = cloud
                if self.device.is_cuda:  # pinned source: an asynchronous copy
                    wp.copy(self._points, self._points_host, dest_offset=w * cap, src_offset=w * cap, count=k)
        # A captured launch must cover the whole capacity: the count on the device decides which threads work.
        captured = self.use_graph or self._captured_by_owner
        self._launch_points = cap if captured else int(counts.max(initial=0))

    def _run(self) -> None:
        if not self.use_graph:
            self._launch()
            return
        cur = self._cur
        if self._graphs[cur] is None:
            wp.load_module(kmap, device=self.device)  # compile before capture, without running a frame
            if self._tiled is not None:
                wp.load_module(self._tiled[0].module, device=self.device)
            with wp.ScopedCapture(device=self.device, force_module_load=False) as capture:
                self._launch()
            self._graphs[cur] = capture.graph
        wp.capture_launch(self._graphs[cur])

    def _launch(self) -> None:
        """The fixed kernel sequence of one frame (graph-capturable: no host reads, no allocations).

        Reads Gamma and M_hat from buffer ``cur`` and writes buffer ``1 - cur``.
        """
        cfg, dev, n = self.config, self.device, self.nworld
        grid = (n, cfg.ny, cfg.nx)
        src, dst = self._cur, 1 - self._cur
        if self._launch_points > 0:
            wp.launch(kmap.stamp_points, dim=(n, self._launch_points), device=dev,
                      inputs=[cfg.resolution, cfg.z_min, cfg.z_max, 0.5 * cfg.body_length, 0.5 * cfg.body_width,
                              cfg.max_range, self._points, self._count, self._sensor_to_map, self._robot_pose_map,
                              self._frame_stamp],
                      outputs=[self._stamp, self._kept])
        model = [self._model, self._weights]
        state = [self._gammas[src], self._occupancies[src], self._shift, self._reset, self._dt]
        if self._tiled is not None:
            kernel, tiles, scratch = self._tiled
            wp.launch_tiled(kernel, dim=(n, tiles), block_dim=_TILED_BLOCK_DIM, device=dev,
                            inputs=[*model, self._stamp, self._frame_stamp, *state, scratch],
                            outputs=[self._point_map, self._convolved, self._gammas[dst], self._occupancies[dst]])
            return
        if _FUSED_CONVOLUTION["cuda" if dev.is_cuda else "cpu"]:
            wp.launch(kmap.update_cells_stamped, dim=grid, device=dev,
                      inputs=[*model, self._stamp, self._frame_stamp, *state],
                      outputs=[self._point_map, self._convolved, self._gammas[dst], self._occupancies[dst]])
            return
        wp.launch(kmap.convolve_rows_stamped, dim=grid, device=dev, inputs=[self._weights, self._stamp, self._frame_stamp],
                  outputs=[self._point_map, self._rows])
        wp.launch(kmap.update_cells, dim=grid, device=dev, inputs=[*model, self._rows, self._point_map, *state],
                  outputs=[self._convolved, self._gammas[dst], self._occupancies[dst]])

    def _map_view(self, w: int, num_points: int, held: bool) -> OccupancyMap:
        res = self.config.resolution
        ox, oy = (int(v) for v in self._origin_cells[w])
        key = (self._cur, w)
        views = self._views.get(key)
        if views is None:  # per-world views of the buffers, made once per parity (indexing costs microseconds)
            views = self._views[key] = (self._point_map[w], self._convolved[w], self._gammas[self._cur][w],
                                        self._occupancies[self._cur][w])
        return OccupancyMap(
            point_map=views[0], convolved=views[1], confidence=views[2], occupancy=views[3], origin=(ox * res, oy * res), origin_cells=(ox, oy), resolution=res,
            t=float(self._t_prev[w]), num_points=num_points, held=held, _kept=self._kept, _world=w)

    # Batched views for consumers that process every world at once (the Poisson stage).
    @property
    def occupancy_batch(self) -> wp.array:
        """(nworld, ny, nx) M_hat of every world after the last update (the buffer alternates between frames)."""
        return self._occupancies[self._cur]

    @property
    def confidence_batch(self) -> wp.array:
        """(nworld, ny, nx) Gamma of every world after the last update (the buffer alternates between frames)."""
        return self._gammas[self._cur]
