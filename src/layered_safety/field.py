"""The safety field h(x, y, theta, t) of one world after a Poisson solve, and its batched queries.

A :class:`SafetyField` views the solver's device buffers: it is valid until the next solve of the
:class:`~layered_safety.PoissonSafetyFunction` that made it (a later query raises
:class:`~layered_safety.errors.SolverError` rather than silently reading the new frame); call
:meth:`SafetyField.copy` to keep one.

Queries take M states (M, 3) world (x, y, theta) (float32/float64, metres and radians) and run one
kernel (``kernels/field.py``) that interpolates h, its gradient and dh/dt trilinearly in (x, y, theta),
theta periodic, and extrapolates in time with eq. (extrapolation):

    h(chi, t) = h0(chi) + dh/dt(chi) (t - t0),   grad h(chi, t) = grad h0(chi) + grad dh/dt(chi) (t - t0).

Inside the window (the box of cell edges) the interpolation mirrors ghost cells across the border, so a
Dirichlet border reads h = 0 exactly on the window edge. Outside the window the answer is conservative:
``h = min(h*, 0) - dh0 d`` with h* the (extrapolated) value at the nearest window point and d the
distance to it, the x-y gradient ``-dh0 (p - p*) / d`` points back in. Non-finite states or times give
NaN in every output and ``status == 2`` (never a valid-looking number).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from layered_safety.kernels import field as kfield

from .errors import InputShapeError, SolverError

STATUS_INSIDE = 0
STATUS_OUTSIDE = 1
STATUS_INVALID = 2


@dataclass
class FieldSample:
    """What :meth:`SafetyField.evaluate` returns for M states (float64 NumPy arrays)."""

    h: np.ndarray
    """(M,) h(chi, t), metres (NaN for non-finite input)."""
    grad: np.ndarray
    """(M, 3) (dh/dx, dh/dy, dh/dtheta) at (chi, t): 1, 1, metres per radian."""
    dhdt: np.ndarray
    """(M,) dh/dt, metres per second."""
    status: np.ndarray
    """(M,) int: 0 inside the window, 1 outside (conservative answer), 2 non-finite input (NaN outputs)."""

    @property
    def valid(self) -> np.ndarray:
        """(M,) bool: the input was finite (status != 2)."""
        return self.status != STATUS_INVALID


@dataclass
class SolveDiagnostics:
    """How the solve that produced a field went."""

    solver: str
    """"multigrid" or "sor" (the configured one; see ``fallback``)."""
    sweeps: int
    """Fine-level relaxation sweeps (multigrid: smoothing sweeps on the finest level, SOR: SOR sweeps)."""
    cycles: int
    """Multigrid V-cycles (0 for SOR)."""
    residual: float
    """Final relative residual ||b - A h|| / ||b|| of this world (over all slices)."""
    converged: bool
    """True only when ``residual <= tolerance``."""
    fallback: bool
    """Multigrid stalled and the solve finished with SOR."""
    seconds: float
    """Wall time of the whole update (lifting to derivatives), seconds, device synchronised."""
    lattice_reset: bool
    """The window origin left the previous frame's cell lattice: cold start, dh/dt = 0."""
    levels: int
    """Multigrid levels."""
    checks: int = 0
    """Residual checks in the convergence loop (the initial residual not counted): fewer than ``cycles`` where
    ``PoissonConfig.max_skipped_checks`` let V-cycles go unchecked."""


class _QueryCache:
    """Device buffers for queries, reused while M repeats (the predictive filter queries ~21 states often)."""

    def __init__(self, device):
        self.device = device
        self._m = -1
        self.states = self.sample = None
        self.user = None  # the field whose scalars the recorded launch holds
        self.cmd = None  # the recorded query launch for this M (its scalars are set per call)

    def get(self, m: int):
        if m != self._m:
            dev = self.device
            cap = max(m, 1)
            self.states = wp.zeros((cap, 4), dtype=wp.float64, device=dev)
            self.sample = wp.zeros((cap, 6), dtype=wp.float64, device=dev)
            self.cmd = None
            self._m = m
        return self


class SafetyField:
    """h over the lifted domain of one world: K slices of (ny, nx) cells.

    Attributes:
        values: (K, ny, nx) float64 Warp array, h indexed [k, iy, ix], metres.
        clearance: (K, ny, nx) float32 Warp array, the lifted signed clearance phi, metres.
        dhdt_grid: (K, ny, nx) float64 Warp array, dh/dt, metres per second.
        origin: world (x, y) of the lower-left corner of cell [0, 0], metres.
        resolution: cell side, metres.
        thetas: (K,) slice orientations theta_k = k P / K, radians.
        period: P, radians.
        t: time of the solve, seconds.
    """

    def __init__(self, packed, values, clearance, dhdt_grid, dirichlet, world, origin, resolution, thetas, period,
                 t, dh0, cache, owner=None, generation=0, diagnostics=None):
        self._packed = packed
        self.values = values
        self.clearance = clearance
        self.dhdt_grid = dhdt_grid
        self._dirichlet = dirichlet
        self._world = world
        self.origin = origin
        self.resolution = resolution
        self.thetas = thetas
        self.period = period
        self.t = t
        self.dh0 = dh0
        self._cache = cache
        self._owner = owner
        self._generation = generation
        self._diagnostics = diagnostics
        self.device = packed.device

    @classmethod
    def _from_owner(cls, owner, w: int, origin, t: float) -> "SafetyField":
        return cls(owner._field, owner._u[w], owner._phi[w], owner._dhdt[w], owner._dirichlet, w, origin,
                   owner.map_config.resolution, owner.thetas.copy(), owner.period, t, owner.config.dh0,
                   owner._query_cache, owner, owner._generation)

    # ------------------------------------------------------------------ bookkeeping
    def _check_fresh(self) -> None:
        if self._owner is not None and self._owner._generation != self._generation:
            raise SolverError("SafetyField: this field was superseded by a later solve of its PoissonSafetyFunction "
                              "(its buffers now hold the new frame); call .copy() to keep a field")

    @property
    def shape(self) -> tuple[int, int, int]:
        """(K, ny, nx)."""
        return tuple(self.values.shape)

    @property
    def diagnostics(self) -> SolveDiagnostics:
        """Sweeps, cycles, residual, converged, fallback, seconds (read from the device on first access)."""
        if self._diagnostics is None:
            self._check_fresh()
            self._diagnostics = SolveDiagnostics(**self._owner._read_diagnostics(self._world))
        return self._diagnostics

    @property
    def converged(self) -> bool:
        """True when the solve met its tolerance (a field that did not must not be trusted blindly)."""
        return self.diagnostics.converged

    def copy(self) -> "SafetyField":
        """An independent copy that later solves do not touch."""
        self._check_fresh()
        diag = self.diagnostics
        w = self._world
        packed = wp.clone(self._packed[w:w + 1])
        dirichlet = wp.clone(self._dirichlet[w:w + 1])
        return SafetyField(packed, wp.clone(self.values), wp.clone(self.clearance), wp.clone(self.dhdt_grid),
                           dirichlet, 0, self.origin, self.resolution, self.thetas.copy(), self.period, self.t,
                           self.dh0, _QueryCache(self.device), None, 0, diag)

    def slice_index(self, theta) -> np.ndarray | int:
        """Index of the slice nearest to ``theta`` (radians), periodic."""
        k = len(self.thetas)
        idx = np.mod(np.rint(np.asarray(theta, dtype=np.float64) / (self.period / k)), k).astype(np.int64)
        return int(idx) if idx.ndim == 0 else idx

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """World x (nx,) and y (ny,) of the cell centres, metres."""
        _, ny, nx = self.shape
        xs = self.origin[0] + (np.arange(nx) + 0.5) * self.resolution
        ys = self.origin[1] + (np.arange(ny) + 0.5) * self.resolution
        return xs, ys

    # ------------------------------------------------------------------ queries
    def evaluate(self, states, t=None) -> FieldSample:
        """h, grad h and dh/dt at M states in one kernel launch.

        Args:
            states: (M, 3) or (3,) world (x, y, theta), metres and radians, float32/float64.
            t: None (the solve's time t0: no extrapolation), a scalar or (M,) times, seconds.

        Returns:
            A :class:`FieldSample` (float64). Non-finite rows give NaN outputs and status 2.
        """
        self._check_fresh()
        arr = np.asarray(states)
        if arr.dtype.kind != "f":
            if arr.dtype.kind in "iu":
                arr = arr.astype(np.float64)
            else:
                raise InputShapeError(f"states: expected a float array (M, 3), got dtype {arr.dtype}")
        if arr.ndim == 1:
            arr = arr[None]
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise InputShapeError(f"states: expected shape (M, 3) world (x, y, theta), got {np.shape(states)}")
        m = arr.shape[0]
        if t is None:
            times = np.full(m, self.t)
        else:
            tt = np.asarray(t, dtype=np.float64)
            if tt.ndim == 0:
                times = np.full(m, float(tt))
            elif tt.shape == (m,):
                times = tt
            else:
                raise InputShapeError(f"t: expected None, a scalar or shape ({m},), got shape {tt.shape}")
        if m == 0:
            e = np.zeros(0)
            return FieldSample(e, np.zeros((0, 3)), e.copy(), np.zeros(0, dtype=np.int32))
        buf = self._cache.get(m)
        if self.device.is_cpu:
            host = buf.states.numpy()  # a view of the buffer on the CPU: no copy
            host[:, :3] = arr
            host[:, 3] = times
        else:
            host = np.empty((m, 4))
            host[:, :3] = arr
            host[:, 3] = times
            buf.states.assign(host)
        if buf.cmd is None or buf.user is not self:
            k = len(self.thetas)
            buf.cmd = wp.launch(kfield.query, dim=m, device=self.device,
                                inputs=[self._world, wp.float64(self.origin[0]), wp.float64(self.origin[1]),
                                        wp.float64(self.resolution), wp.float64(self.period / k), wp.float64(self.t),
                                        wp.float64(self.dh0), self._packed, self._dirichlet, buf.states],
                                outputs=[buf.sample], record_cmd=True)
            buf.user = self
        buf.cmd.launch()
        out = buf.sample.numpy().copy()
        return FieldSample(out[:, 0], out[:, 1:4], out[:, 4], out[:, 5].astype(np.int32))

    def value(self, states, t=None) -> np.ndarray:
        """(M,) h at the states (and times), metres."""
        return self.evaluate(states, t).h

    def gradient(self, states, t=None) -> np.ndarray:
        """(M, 3) (dh/dx, dh/dy, dh/dtheta) at the states (and times)."""
        return self.evaluate(states, t).grad

    def dhdt(self, states) -> np.ndarray:
        """(M,) dh/dt at the states, metres per second."""
        return self.evaluate(states).dhdt
