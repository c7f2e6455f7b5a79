"""The perception pipeline: point cloud -> occupancy map -> Poisson safety function, one call per frame.

:class:`PerceptionPipeline` owns an :class:`~layered_safety.OccupancyMapper` and a
:class:`~layered_safety.PoissonSafetyFunction` on one device for ``nworld`` worlds and runs

    pre-filter -> M0 -> M_bar -> Gamma -> M_hat -> lifting -> forcing -> Poisson solve -> dh/dt -> derivatives

per frame. On CUDA (``use_graph``) the whole sequence is ONE captured CUDA graph: the mapper's three
kernels, a device copy of M_hat into the solver's input and the solver's launch sequence, including its
convergence loop (``wp.capture_while``, checked on the device), with no host synchronisation between the
stages. Point clouds of any size up to the mapper's capacity replay the same graph: the point buffer has
a fixed capacity and the point count lives on the device. The mapper keeps Gamma and M_hat in two
buffers that swap every frame, and the solver starts a cold solve with a full-multigrid pass, so there is one
graph per (parity, cold/warm), each captured on first use.
The host waits once per frame, after the graph, for the solver's diagnostics.

On the CPU (or with ``use_graph=False``) the same stages run as the plain sequence of launches.
"""

from __future__ import annotations

import time

import numpy as np
import warp as wp

from ._device import resolve_device
from .config import MapConfig, PoissonConfig
from .errors import InputShapeError
from .footprint import Footprint
from .mapping import OccupancyMapper
from .poisson import PoissonSafetyFunction


class _PipelinePoisson(PoissonSafetyFunction):
    """The Poisson stage of a pipeline: while the pipeline's hook is set, launching a frame means replaying
    the pipeline's combined graph (mapping + solve) instead of the solver's own sequence."""

    _pipeline_hook = None

    def _execute(self, source: str) -> None:
        if self._pipeline_hook is not None and source == "occupancy":
            self._pipeline_hook()
            return
        super()._execute(source)


class PerceptionPipeline:
    """Point clouds to safety fields for ``nworld`` robots or simulated worlds at once.

    Args:
        map_config: the occupancy map (grid, filters, confidence); None: ``MapConfig()``.
        footprint: the robot's :class:`~layered_safety.Footprint`; None: ``Footprint.go2()``.
        poisson_config: the Poisson stage; None: ``PoissonConfig()``.
        device: Warp device of every buffer and launch (None: Warp's current device).
        nworld: worlds per launch (1 for one robot; :meth:`update_batch` serves more).
        use_graph: run each frame as one captured CUDA graph (None: on CUDA devices only).
        cpu_threads: CPU device only: threads of the Poisson solve, each on its own slices (1, the default, or
            "auto": one per core; see :class:`~layered_safety.PoissonSafetyFunction`).
    """

    def __init__(self, map_config: MapConfig | None = None, footprint: Footprint | None = None,
                 poisson_config: PoissonConfig | None = None, device=None, nworld: int = 1,
                 use_graph: bool | None = None, cpu_threads: int | str = 1):
        self.device = resolve_device(device)
        self.map_config = map_config if map_config is not None else MapConfig()
        self.footprint = footprint if footprint is not None else Footprint.go2()
        self.poisson_config = poisson_config if poisson_config is not None else PoissonConfig()
        self.use_graph = self.device.is_cuda if use_graph is None else bool(use_graph and self.device.is_cuda)
        # The stages never capture on their own: the pipeline captures both as one graph.
        self.mapper = OccupancyMapper(self.map_config, device=self.device, nworld=nworld, use_graph=False)
        self.mapper._captured_by_owner = self.use_graph
        self.poisson = _PipelinePoisson(self.map_config, self.footprint, self.poisson_config, device=self.device,
                                        nworld=nworld, use_graph=False, cpu_threads=cpu_threads)
        self.nworld = self.mapper.nworld
        self._graphs = {}
        """Captured frames by (mapper buffer parity, solver cold start): the host-side choices the launch
        sequence depends on (a cold solve starts with a full-multigrid pass, a warm one from the last solution)."""
        self._graph_capacity = None
        self._fused = self.use_graph
        """Run a frame as the one fused sequence (what the graph holds). True on CUDA with graphs; tests set it
        on the CPU, where the sequence runs uncaptured, to check the graph path's bookkeeping there."""
        self._fields = None
        self.last_seconds = 0.0
        """Host wall time of the last update (validation, upload, graph, wait for the device), seconds."""

    # ------------------------------------------------------------------ public API
    def update(self, points, sensor_pose, t: float, robot_pose=None):
        """One frame of one robot (``nworld == 1``).

        Args:
            points: (N, 3) float32/float64 NumPy or Warp array, metres, sensor frame.
            sensor_pose: (x, y, z, yaw) of the sensor in the world, or a 4 x 4 world-from-sensor transform.
            t: timestamp, seconds; must exceed the previous frame's.
            robot_pose: (x, y, yaw) of the robot (default: the sensor pose projected to the ground).

        Returns:
            ``(OccupancyMap, SafetyField)`` of this frame. Both view the stages' buffers and stay valid until
            the next update. ``SafetyField.converged`` is False when the solver did not reach its tolerance:
            a field that is not certified says so. A rejected frame raises and leaves both stages as they were.
            A frame held by ``MapConfig.empty_cloud="hold"`` (an empty cloud) returns the previous field
            unchanged, with its own (older) ``t``.
        """
        if self.nworld != 1:
            raise InputShapeError(f"update() serves one world; this pipeline has nworld={self.nworld}: "
                                  "use update_batch()")
        maps, fields = self.update_batch([points], [sensor_pose], t, None if robot_pose is None else [robot_pose])
        return maps[0], fields[0]

    def update_batch(self, points, sensor_poses, t, robot_poses=None):
        """One frame of every world in one launch sequence.

        Args:
            points: a sequence of ``nworld`` (N_w, 3) arrays, or one (nworld, N, 3) array.
            sensor_poses: ``nworld`` sensor poses ((x, y, z, yaw) or 4 x 4 each).
            t: one timestamp for all worlds, or ``nworld`` of them, seconds.
            robot_poses: None, or ``nworld`` robot poses (x, y, yaw).

        Returns:
            ``(maps, fields)``: lists of ``nworld`` :class:`~layered_safety.OccupancyMap` and
            :class:`~layered_safety.SafetyField`.
        """
        start = time.perf_counter()
        mapper, psf = self.mapper, self.poisson
        pending = mapper._prepare(points, sensor_poses, t, robot_poses)
        if self._fields is not None and bool(np.all(pending.held)):
            # Every world got an empty cloud under empty_cloud="hold": no new evidence, so neither the map nor
            # the field changes; the field keeps its time, so its age (and a filter's staleness check) grows.
            maps = [mapper._map_view(w, 0, True) for w in range(self.nworld)]
            self.last_seconds = time.perf_counter() - start
            return maps, self._fields
        # The solver's own checks come before anything changes, so a frame either stage rejects leaves both as
        # they were (the mapper commits last).
        times = psf._check_times(pending.times)
        if not self._fused:
            mapper._run()
            fields = psf.update_batch(mapper._occupancies[1 - mapper._cur], pending.new_origin, times,
                                      self.map_config.resolution)
            self._fields = fields
            maps = mapper._commit(pending)
            self.last_seconds = time.perf_counter() - start
            return maps, fields
        if self._graph_capacity != mapper._capacity:  # the point buffer was reallocated: recapture
            self._graphs = {}
            self._graph_capacity = mapper._capacity
        origins = (pending.new_origin * self.map_config.resolution).astype(np.float64)
        psf._pipeline_hook = self._replay
        try:
            # Validates the solver's own inputs (time), stages its per-world scalars, replays the graph
            # through the hook, waits for the device once, and only then advances the solver's state.
            fields = psf._run("occupancy", origins, times)
        finally:
            psf._pipeline_hook = None
        self._fields = fields
        maps = mapper._commit(pending)
        self.last_seconds = time.perf_counter() - start
        return maps, fields

    @property
    def occupancy_batch(self) -> wp.array:
        """(nworld, ny, nx) M_hat of every world after the last update."""
        return self.mapper.occupancy_batch

    # ------------------------------------------------------------------ the graph
    def _launch(self) -> None:
        """Every kernel of one frame, in order (graph-capturable: no host reads, no allocations)."""
        mapper, psf = self.mapper, self.poisson
        mapper._launch()
        # M_hat of this frame (the buffer the mapper writes on this parity) is the solver's input; the solver
        # copies it into its own grid inside its launch sequence.
        psf._occ_src = mapper._occupancies[1 - mapper._cur]
        psf._launch("occupancy")

    def _replay(self) -> None:
        # Called by the solver's _run once it has staged this frame, so its cold/warm choice is already made.
        if not self.use_graph:
            self._launch()
            return
        wp.capture_launch(self._frame_graph())

    def _frame_graph(self):
        """This frame's captured graph (captured on first use of its key)."""
        key = (self.mapper._cur, bool(getattr(self.poisson, "_cold_start", False)))
        graph = self._graphs.get(key)
        if graph is None:
            from layered_safety.kernels import field, lifting, mapping, poisson

            for module in (mapping, lifting, poisson, field):  # compile before capture, without running a frame
                wp.load_module(module, device=self.device)
            with wp.ScopedCapture(device=self.device, force_module_load=False) as capture:
                self._launch()
            graph = self._graphs[key] = capture.graph
        return graph
