"""Configurations as data: frozen dataclasses in SI units with documented defaults.

Every stage of the pipeline takes one of these. Defaults are the values the paper's authors used
on a Unitree Go2 with a Livox Mid-360 unless a field says otherwise.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from .errors import ConfigError

MAP_METHODS = ("custom", "standard", "naive")
EMPTY_CLOUD_POLICIES = ("hold", "decay", "raise")


def _require(cond: bool, message: str) -> None:
    if not cond:
        raise ConfigError(message)


@dataclass(frozen=True)
class MapConfig:
    """Occupancy mapping (paper section "Occupancy Mapping").

    The map is a world-aligned window of ``size_cells`` cells centred on the robot. Cell ``[iy, ix]``
    of a map with lower-left corner ``origin`` has its centre at ``origin + ((ix + 1/2) res, (iy + 1/2) res)``.
    """

    size_cells: tuple[int, int] = (120, 120)
    """(nx, ny): number of cells along world x and y."""
    resolution: float = 1.0 / 30.0
    """Cell side length, metres."""
    z_min: float = 0.05
    """Points at or below this height above the ground (world z = 0) are ground returns and dropped, metres."""
    z_max: float = 0.80
    """Points at or above this height are overhead and dropped, metres."""
    body_length: float = 0.50
    """Length (along the robot's x) of the box around the robot whose points are self detections, metres."""
    body_width: float = 0.25
    """Width (along the robot's y) of that box, metres."""
    kernel_radius: int = 4
    """Radius r of the Gaussian kernel K in cells; its support is (2r+1) x (2r+1) (9 x 9 by default)."""
    kernel_sigma: float = 2.0
    """Standard deviation of K, cells. K is unnormalised: K(0) = 1."""
    evidence_threshold: float = 1.0
    """Switching level sigma of eq. (continuous_confidence): confidence grows where M_bar >= sigma."""
    beta_plus: float = 4.0
    """Growth gain beta+, 1/s: dGamma/dt = beta+ M_bar (1 - Gamma) where M_bar >= sigma."""
    beta_minus: float = 2.0
    """Decay rate beta-, 1/s: dGamma/dt = -beta- Gamma where M_bar < sigma."""
    tau_high: float = 0.83
    """Hysteresis: a cell becomes occupied when Gamma >= tau_high."""
    tau_low: float = 0.50
    """Hysteresis: a cell becomes free when Gamma <= tau_low."""
    gamma0: float = 0.0
    """Initial confidence Gamma_0 of every cell, and of cells that enter the rolling window."""
    max_range: float = 5.0
    """Points farther than this from the sensor are dropped, metres."""
    method: str = "custom"
    """"custom" (the paper's full algorithm), "standard" (confidence from M0 without spatial smoothing and a
    single threshold) or "naive" (the instantaneous point map M0 is the map): the baselines of Table I."""
    standard_threshold: float = 0.5
    """Single confidence threshold of the "standard" baseline."""
    first_dt: float = 0.1
    """Integration interval of the first frame, which has no previous timestamp, seconds (0: the first frame
    only sets Gamma = Gamma_0 and the map stays free)."""
    empty_cloud: str = "hold"
    """What a frame with zero points means: "hold" (a sensor drop-out: the frame is skipped, the map and the
    previous timestamp stay as they were and the result says ``held``), "decay" (nothing was seen anywhere:
    confidence decays over the interval) or "raise" (an :class:`~layered_safety.errors.PointCloudError`)."""
    max_points: int = 8_388_608
    """Largest accepted cloud; larger ones raise. Buffers grow on demand up to this size."""

    def __post_init__(self):
        nx, ny = self.size_cells
        _require(int(nx) == nx and int(ny) == ny and nx >= 4 and ny >= 4,
                 f"MapConfig.size_cells must be two integers >= 4, got {self.size_cells!r}")
        object.__setattr__(self, "size_cells", (int(nx), int(ny)))
        _require(self.resolution > 0 and math.isfinite(self.resolution),
                 f"MapConfig.resolution must be a positive number of metres, got {self.resolution!r}")
        _require(self.z_max > self.z_min, f"MapConfig needs z_max > z_min, got z_min={self.z_min}, z_max={self.z_max}")
        _require(self.body_length >= 0 and self.body_width >= 0,
                 f"MapConfig body box must be non-negative, got {self.body_length} x {self.body_width}")
        _require(int(self.kernel_radius) == self.kernel_radius and self.kernel_radius >= 0,
                 f"MapConfig.kernel_radius must be a non-negative integer, got {self.kernel_radius!r}")
        _require(self.kernel_sigma > 0, f"MapConfig.kernel_sigma must be > 0 cells, got {self.kernel_sigma}")
        _require(self.evidence_threshold > 0, f"MapConfig.evidence_threshold must be > 0, got {self.evidence_threshold}")
        _require(self.beta_plus > 0 and self.beta_minus > 0,
                 f"MapConfig gains must be > 0, got beta_plus={self.beta_plus}, beta_minus={self.beta_minus}")
        _require(0.0 <= self.tau_low < self.tau_high <= 1.0,
                 f"MapConfig needs 0 <= tau_low < tau_high <= 1, got tau_low={self.tau_low}, tau_high={self.tau_high}")
        _require(0.0 <= self.gamma0 <= 1.0, f"MapConfig.gamma0 must lie in [0, 1], got {self.gamma0}")
        _require(0.0 <= self.standard_threshold <= 1.0,
                 f"MapConfig.standard_threshold must lie in [0, 1], got {self.standard_threshold}")
        _require(self.max_range > 0, f"MapConfig.max_range must be > 0 m, got {self.max_range}")
        _require(self.method in MAP_METHODS, f"MapConfig.method must be one of {MAP_METHODS}, got {self.method!r}")
        _require(self.first_dt >= 0, f"MapConfig.first_dt must be >= 0 s, got {self.first_dt}")
        _require(self.empty_cloud in EMPTY_CLOUD_POLICIES,
                 f"MapConfig.empty_cloud must be one of {EMPTY_CLOUD_POLICIES}, got {self.empty_cloud!r}")
        _require(self.max_points >= 1, f"MapConfig.max_points must be >= 1, got {self.max_points}")

    @property
    def nx(self) -> int:
        return self.size_cells[0]

    @property
    def ny(self) -> int:
        return self.size_cells[1]

    @property
    def extent(self) -> tuple[float, float]:
        """Window size (x, y) in metres."""
        return self.nx * self.resolution, self.ny * self.resolution

    def replace(self, **changes) -> "MapConfig":
        return dataclasses.replace(self, **changes)


# ---------------------------------------------------------------------------------------------------------------
# Safety filters (issue 4): body-frame velocity limits, the real-time ISSf CBF-QP (eq. "our-Issf"), the predictive
# SQP-MPC with discrete-time CBFs (eq. "NMPC") and their layering. Platform values live in presets/<platform>.toml.

FILTER_CONSTRAINTS = ("dcbf", "state")


def _interval(name: str, value) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(f"VelocityLimits.{name} must be a (lo, hi) pair of numbers, got {value!r}") from None
    _require(math.isfinite(lo) and math.isfinite(hi) and lo <= hi,
             f"VelocityLimits.{name} must be finite with lo <= hi, got {value!r}")
    return lo, hi


@dataclass(frozen=True)
class VelocityLimits:
    """Box limits on the body-frame command (vx forward, vy left, wz counter-clockwise; REP 103).

    Each field is a finite (lo, hi) pair with lo <= hi. A box that does not contain zero is allowed (a robot that
    must keep walking) but then the zero-velocity fallback of the filters is clipped into it.
    """

    vx: tuple[float, float]
    """Forward speed range, m/s."""
    vy: tuple[float, float]
    """Leftward speed range, m/s."""
    wz: tuple[float, float]
    """Yaw-rate range, rad/s."""

    def __post_init__(self):
        for name in ("vx", "vy", "wz"):
            object.__setattr__(self, name, _interval(name, getattr(self, name)))

    @property
    def lower(self) -> tuple[float, float, float]:
        """(vx_lo, vy_lo, wz_lo)."""
        return self.vx[0], self.vy[0], self.wz[0]

    @property
    def upper(self) -> tuple[float, float, float]:
        """(vx_hi, vy_hi, wz_hi)."""
        return self.vx[1], self.vy[1], self.wz[1]

    def clip(self, mu_body):
        """Clip a body-frame command (3,) into the box; returns a float64 NumPy array."""
        import numpy as np

        return np.clip(np.asarray(mu_body, dtype=np.float64), self.lower, self.upper)

    def contains(self, mu_body, tol: float = 1e-9) -> bool:
        """True when the body-frame command lies in the box up to ``tol``."""
        return all(lo - tol <= float(v) <= hi + tol for v, lo, hi in zip(mu_body, self.lower, self.upper))

    @classmethod
    def from_dict(cls, table: dict) -> "VelocityLimits":
        """From a ``[limits]`` TOML table with keys vx, vy, wz; unknown or missing keys raise."""
        unknown = set(table) - {"vx", "vy", "wz"}
        _require(not unknown, f"[limits]: unknown key(s) {sorted(unknown)}")
        missing = {"vx", "vy", "wz"} - set(table)
        _require(not missing, f"[limits]: missing key(s) {sorted(missing)}")
        return cls(vx=tuple(table["vx"]), vy=tuple(table["vy"]), wz=tuple(table["wz"]))


@dataclass(frozen=True)
class RealTimeConfig:
    """Real-time ISSf CBF-QP of eq. "our-Issf": grad h . mu + dh/dt >= -alpha h + (1/epsilon) |grad h|^2."""

    alpha: float = 2.0
    """Class-K gain alpha, 1/s (the paper does not state its value)."""
    epsilon: float = 5.0
    """ISSf robustness parameter epsilon > 0; ``math.inf`` switches the robustness term off (plain CBF-QP)."""
    infeasible_slack: float = 0.0
    """What an infeasible call (no command within the limits satisfies the constraint) returns. 0: the exact
    maximiser of the constraint value over the box (a box vertex wherever the gradient component is non-zero).
    s in (0, 1): the command closest to the reference among those whose constraint value is within
    s (g_max - g_min) of the maximum g_max (g_min: the minimum over the box). The exact maximiser jumps between
    opposite box faces when a small gradient component changes sign; with a slack those components stay near the
    reference, at the price of at most that fraction of the achievable constraint value. Opt-in, not yet
    evaluated in closed loop."""

    def __post_init__(self):
        _require(math.isfinite(self.alpha) and self.alpha > 0,
                 f"RealTimeConfig.alpha must be > 0 1/s, got {self.alpha!r}")
        _require(0.0 <= self.infeasible_slack < 1.0,
                 f"RealTimeConfig.infeasible_slack must lie in [0, 1), got {self.infeasible_slack!r}")
        _require(self.epsilon > 0 and not math.isnan(self.epsilon),
                 f"RealTimeConfig.epsilon must be > 0 (or inf), got {self.epsilon!r}")


@dataclass(frozen=True)
class PredictiveConfig:
    """Predictive SQP-MPC of eq. "NMPC" with DCBF constraints h(xi_{i+1}, t_{i+1}) >= rho h(xi_i, t_i)."""

    horizon: int = 20
    """Number of steps N (prediction horizon T = N dt)."""
    dt: float = 0.05
    """Step delta_t, seconds."""
    weights: tuple[float, float, float] = (5.0, 5.0, 1.0)
    """Diagonal of R for (vx, vy, wz) in the cost sum (mu_d - nu_i)^T R (mu_d - nu_i)."""
    rho: float | None = None
    """DCBF decay rho in (0, 1]; None: exp(-dt)."""
    constraint: str = "dcbf"
    """"dcbf" (the paper's predictive layer) or "state" (the state-constrained baseline, h(xi_i, t_i) >= 0)."""
    max_iterations: int = 20
    """SQP iteration cap."""
    step_tolerance: float = 1e-3
    """SQP stops when the infinity norm of the accepted input step falls below this, m/s (rad/s for wz). The SQP
    uses the cost Hessian only (the field gives no second derivatives), so it converges linearly; 1e-3 m/s is far
    below any robot's velocity tracking error."""
    slack_penalty: float = 1e4
    """L1 penalty on the slack of each softened DCBF row (and on violations in the merit function)."""
    violation_tolerance: float = 1e-3
    """A plan whose worst DCBF violation exceeds this (units of h: metres for a Poisson safety function with
    dh0 = 1, i.e. 1 mm, a thirtieth of a default map cell) is not reported as satisfying its constraints. On grid
    fields the SQP can stall at the gradient kinks of the trilinear interpolation a few 1e-4 short of feasibility."""
    osqp_eps: float = 1e-5
    """Absolute and relative tolerance of each OSQP subproblem (solutions are then polished on the active set)."""

    def __post_init__(self):
        _require(int(self.horizon) == self.horizon and self.horizon >= 1,
                 f"PredictiveConfig.horizon must be an integer >= 1, got {self.horizon!r}")
        object.__setattr__(self, "horizon", int(self.horizon))
        _require(math.isfinite(self.dt) and self.dt > 0, f"PredictiveConfig.dt must be > 0 s, got {self.dt!r}")
        w = tuple(float(v) for v in self.weights)
        _require(len(w) == 3 and all(math.isfinite(v) and v > 0 for v in w),
                 f"PredictiveConfig.weights must be three numbers > 0, got {self.weights!r}")
        object.__setattr__(self, "weights", w)
        _require(self.rho is None or (math.isfinite(self.rho) and 0.0 < self.rho <= 1.0),
                 f"PredictiveConfig.rho must lie in (0, 1] or be None, got {self.rho!r}")
        _require(self.constraint in FILTER_CONSTRAINTS,
                 f"PredictiveConfig.constraint must be one of {FILTER_CONSTRAINTS}, got {self.constraint!r}")
        _require(int(self.max_iterations) == self.max_iterations and self.max_iterations >= 1,
                 f"PredictiveConfig.max_iterations must be an integer >= 1, got {self.max_iterations!r}")
        _require(self.step_tolerance > 0, f"PredictiveConfig.step_tolerance must be > 0, got {self.step_tolerance!r}")
        _require(self.slack_penalty > 0, f"PredictiveConfig.slack_penalty must be > 0, got {self.slack_penalty!r}")
        _require(self.violation_tolerance >= 0, "PredictiveConfig.violation_tolerance must be >= 0")
        _require(self.osqp_eps > 0, f"PredictiveConfig.osqp_eps must be > 0, got {self.osqp_eps!r}")

    @property
    def rho_value(self) -> float:
        """The DCBF decay actually used: ``rho`` or exp(-dt)."""
        return math.exp(-self.dt) if self.rho is None else float(self.rho)


LAYERED_MODES = ("none", "predictive", "realtime", "multistage", "state_constrained_mpc")


def _default_footprint():
    from .footprint import Footprint

    return Footprint.go2()


def _default_poisson():
    return PoissonConfig()  # defined further down this module; looked up when a LayeredConfig is made


def _table(name: str, value) -> dict:
    _require(isinstance(value, dict), f"[{name}] must be a TOML table, got {type(value).__name__}")
    return {k: tuple(v) if isinstance(v, list) else v for k, v in value.items()}


def _build(cls, name: str, table: dict):
    try:
        return cls(**_table(name, table))
    except TypeError as exc:
        raise ConfigError(f"[{name}]: {exc}") from None


@dataclass(frozen=True)
class LayeredConfig:
    """Everything a :class:`~layered_safety.LayeredSafetyFilter` owns: mapping, Poisson solve, footprint, both layers.

    Presets ``"go2"`` and ``"g1"`` ship as ``presets/<name>.toml`` (:meth:`from_preset`); any TOML file with the same
    tables works (:meth:`from_toml`). Tables: ``[footprint]`` (see ``Footprint.from_dict``), ``[limits]`` (vx, vy, wz
    pairs), ``[realtime]``, ``[predictive]``, ``[layered]`` (the scalar fields below), ``[map]`` and ``[poisson]``
    (overrides of :class:`MapConfig` / :class:`PoissonConfig`); a ``[sim]`` table is ignored here (it describes the
    simulated platform, see :class:`SimConfig`).
    """

    name: str = "custom"
    """Preset name (or file stem) this configuration came from."""
    map: MapConfig = MapConfig()
    """Occupancy mapping."""
    poisson: "PoissonConfig" = dataclasses.field(default_factory=_default_poisson)
    """Poisson safety function solve."""
    footprint: object = dataclasses.field(default_factory=_default_footprint)
    """The robot's :class:`~layered_safety.Footprint` (default: ``Footprint.go2()``)."""
    limits: VelocityLimits | None = None
    """Body-frame velocity limits shared by both layers (None: unlimited)."""
    realtime: RealTimeConfig = RealTimeConfig()
    predictive: PredictiveConfig = PredictiveConfig()
    predictive_rate_hz: float = 20.0
    """Rate of the predictive layer; its command is held (zero-order hold, in the world frame) in between, Hz."""
    max_field_age: float = 0.5
    """A command computed on a field older than this (seconds since its perception frame) is not certified."""

    def __post_init__(self):
        from .footprint import Footprint

        _require(isinstance(self.map, MapConfig), "LayeredConfig.map must be a MapConfig")
        _require(isinstance(self.poisson, PoissonConfig), "LayeredConfig.poisson must be a PoissonConfig")
        _require(isinstance(self.footprint, Footprint), "LayeredConfig.footprint must be a layered_safety.Footprint")
        _require(self.limits is None or isinstance(self.limits, VelocityLimits),
                 "LayeredConfig.limits must be a VelocityLimits or None")
        _require(isinstance(self.realtime, RealTimeConfig) and isinstance(self.predictive, PredictiveConfig),
                 "LayeredConfig.realtime / .predictive must be RealTimeConfig / PredictiveConfig")
        _require(math.isfinite(self.predictive_rate_hz) and self.predictive_rate_hz > 0,
                 f"LayeredConfig.predictive_rate_hz must be > 0 Hz, got {self.predictive_rate_hz!r}")
        _require(self.max_field_age > 0, f"LayeredConfig.max_field_age must be > 0 s, got {self.max_field_age!r}")

    def replace(self, **changes) -> "LayeredConfig":
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_dict(cls, table: dict, name: str = "custom") -> "LayeredConfig":
        """From the tables of a preset TOML file (see the class docstring); unknown tables or keys raise."""
        from .footprint import Footprint

        known = {"name", "footprint", "limits", "realtime", "predictive", "layered", "map", "poisson", "sim"}
        unknown = set(table) - known
        _require(not unknown, f"preset {name!r}: unknown table(s) {sorted(unknown)}; expected {sorted(known)}")
        kwargs = {"name": str(table.get("name", name))}
        if "footprint" in table:
            kwargs["footprint"] = Footprint.from_dict(_table("footprint", table["footprint"]))
        if "limits" in table:
            kwargs["limits"] = VelocityLimits.from_dict(_table("limits", table["limits"]))
        if "realtime" in table:
            kwargs["realtime"] = _build(RealTimeConfig, "realtime", table["realtime"])
        if "predictive" in table:
            kwargs["predictive"] = _build(PredictiveConfig, "predictive", table["predictive"])
        if "map" in table:
            kwargs["map"] = _build(MapConfig, "map", table["map"])
        if "poisson" in table:
            kwargs["poisson"] = _build(PoissonConfig, "poisson", table["poisson"])
        layered = _table("layered", table.get("layered", {}))
        extra = set(layered) - {"predictive_rate_hz", "max_field_age"}
        _require(not extra, f"[layered]: unknown key(s) {sorted(extra)}")
        kwargs.update(layered)
        return cls(**kwargs)

    @classmethod
    def from_toml(cls, path) -> "LayeredConfig":
        """Read a preset-style TOML file."""
        import pathlib
        import tomllib

        p = pathlib.Path(path)
        try:
            table = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ConfigError(f"preset file {str(p)!r} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"preset file {str(p)!r} is not valid TOML: {exc}") from None
        return cls.from_dict(table, name=p.stem)

    @classmethod
    def from_preset(cls, name_or_path) -> "LayeredConfig":
        """A shipped preset by name ("go2", "g1") or a path to a TOML file."""
        import pathlib
        import tomllib
        from importlib import resources

        text = str(name_or_path)
        if text.endswith(".toml") or pathlib.Path(text).is_file():
            return cls.from_toml(text)
        res = resources.files("layered_safety") / "presets" / f"{text}.toml"
        if not res.is_file():
            shipped = sorted(p.name[:-5] for p in (resources.files("layered_safety") / "presets").iterdir()
                             if p.name.endswith(".toml"))
            raise ConfigError(f"unknown preset {text!r}: shipped presets are {shipped}, or pass a .toml path")
        return cls.from_dict(tomllib.loads(res.read_text()), name=text)
# END safety filters (issue 4)


# ---------------------------------------------------------------------------------------------------------------
# Closed-loop simulation (issue 5): the full-order robot, its tracking controller k, the simulated LiDAR and the
# loop rates. Platform values live in the ``[sim]`` table of ``presets/<platform>.toml`` (each number with its source);
# these defaults are the Go2's.


@dataclass(frozen=True)
class TrackingConfig:
    """Low-level velocity tracking controller k of Theorem "main-thm" (first-order velocity loop, saturated).

    Unsaturated, the world-frame velocity error e = chi_dot - mu_s obeys de/dt = -e / tau (plus -dmu_s/dt when
    ``feedforward`` is off), so V = 1/2 |e|^2 has beta = 1/2 and lambda = 2 / tau.
    """

    tau_linear: float = 0.15
    """Time constant of the planar velocity loop, seconds."""
    tau_yaw: float = 0.15
    """Time constant of the yaw-rate loop, seconds."""
    max_accel: float = 4.0
    """Planar acceleration limit (force limit / mass), m/s^2."""
    max_yaw_accel: float = 12.0
    """Yaw acceleration limit (torque limit / yaw inertia), rad/s^2."""
    feedforward: bool = False
    """Add the reference acceleration d mu_s / dt (backward difference) to the command: makes dV/dt = -lambda V hold
    exactly when unsaturated (used by the Theorem test). Real locomotion controllers do not have it."""

    def __post_init__(self):
        _require(self.tau_linear > 0 and self.tau_yaw > 0,
                 f"TrackingConfig time constants must be > 0 s, got {self.tau_linear}, {self.tau_yaw}")
        _require(self.max_accel > 0 and self.max_yaw_accel > 0,
                 f"TrackingConfig limits must be > 0, got {self.max_accel}, {self.max_yaw_accel}")


@dataclass(frozen=True)
class LidarConfig:
    """Simulated Mid-360-like LiDAR cast with ``mujoco.mj_multiRay`` from a site on the robot."""

    position: tuple[float, float, float] = (0.20, 0.0, 0.40)
    """Sensor position in the robot body frame (x forward, y left, z up from the ground), metres."""
    num_azimuth: int = 500
    num_elevation: int = 40
    """num_azimuth x num_elevation rays per frame (20,000 by default)."""
    elevation_min_deg: float = -7.0
    elevation_max_deg: float = 52.0
    """Elevation band of the rays in the sensor frame, degrees (Mid-360 datasheet: -7 to 52)."""
    range_noise: float = 0.01
    """Standard deviation of Gaussian range noise, metres."""
    dropout: float = 0.05
    """Probability that a ray returns nothing."""
    max_range: float = 40.0
    """Farther hits return nothing, metres (Mid-360: 40 m at 10 % reflectivity)."""
    min_range: float = 0.1
    """Nearer hits return nothing (blind zone), metres."""

    def __post_init__(self):
        _require(self.num_azimuth >= 1 and self.num_elevation >= 1,
                 f"LidarConfig ray counts must be >= 1, got {self.num_azimuth} x {self.num_elevation}")
        _require(self.elevation_max_deg >= self.elevation_min_deg, "LidarConfig needs elevation_max_deg >= elevation_min_deg")
        _require(self.range_noise >= 0 and 0.0 <= self.dropout < 1.0,
                 f"LidarConfig needs range_noise >= 0 and 0 <= dropout < 1, got {self.range_noise}, {self.dropout}")
        _require(0 <= self.min_range < self.max_range, "LidarConfig needs 0 <= min_range < max_range")


@dataclass(frozen=True)
class SimConfig:
    """The simulated platform and the closed loop's rates."""

    mass: float = 15.0
    """Base mass, kg."""
    yaw_inertia: float = 0.73
    """Yaw moment of inertia about the base centre, kg m^2."""
    footprint: tuple[float, float] = (0.70, 0.31)
    """Collision box (length along body x, width along body y), metres."""
    body_height: float = 0.40
    """Height of the collision box top above the ground (its bottom is at 0.02 m), metres."""
    tracking: TrackingConfig = TrackingConfig()
    lidar: LidarConfig = LidarConfig()
    physics_hz: float = 500.0
    lidar_hz: float = 10.0
    realtime_hz: float = 100.0
    """Rate at which the safety filter's command() is called (the real-time layer), Hz."""
    ground_truth_hz: float = 10.0
    """Rate of the ground-truth h0 samples used for the robustness metric, Hz (each is one Poisson solve)."""
    effort_weights: tuple[float, float, float] = (1.0, 1.0, 0.1)
    """Diagonal of R in the effort J = int (nu - mu_d)^T R (nu - mu_d) dt."""

    def __post_init__(self):
        _require(self.mass > 0 and self.yaw_inertia > 0, f"SimConfig mass/inertia must be > 0, got {self.mass}, {self.yaw_inertia}")
        _require(len(self.footprint) == 2 and min(self.footprint) > 0, f"SimConfig.footprint must be two lengths > 0, got {self.footprint}")
        _require(self.body_height > 0.02, f"SimConfig.body_height must exceed 0.02 m, got {self.body_height}")
        for name in ("physics_hz", "lidar_hz", "realtime_hz", "ground_truth_hz"):
            _require(getattr(self, name) > 0, f"SimConfig.{name} must be > 0 Hz, got {getattr(self, name)}")
        _require(self.realtime_hz <= self.physics_hz and self.lidar_hz <= self.physics_hz,
                 "SimConfig: the real-time and LiDAR rates cannot exceed the physics rate")
        _require(len(self.effort_weights) == 3 and min(self.effort_weights) >= 0,
                 f"SimConfig.effort_weights must be three numbers >= 0, got {self.effort_weights}")

    @classmethod
    def from_dict(cls, table: dict) -> "SimConfig":
        """Build from a preset's ``[sim]`` table (``tracking`` and ``lidar`` sub-tables); unknown keys raise."""
        table = dict(table)
        sub = {"tracking": TrackingConfig, "lidar": LidarConfig}
        kwargs = {}
        for key, value in table.items():
            if key in sub:
                try:
                    kwargs[key] = sub[key](**{k: tuple(v) if isinstance(v, list) else v for k, v in value.items()})
                except TypeError as exc:
                    raise ConfigError(f"[sim.{key}]: {exc}") from None
            elif key in {f.name for f in dataclasses.fields(cls)}:
                kwargs[key] = tuple(value) if isinstance(value, list) else value
            else:
                raise ConfigError(f"[sim]: unknown key {key!r}")
        return cls(**kwargs)


# ---------------------------------------------------------------------------------------------------
# Poisson safety function (issue 3; owner: Poisson-solver engineer)

POISSON_FORCINGS = ("flux", "constant")
POISSON_BORDERS = ("dirichlet", "neumann")
POISSON_SOLVERS = ("multigrid", "sor")
POST_SMOOTH_TWO_MAX_CELLS = 1 << 23
"""The default finest-level post-smoothing (``PoissonConfig.post_smooth`` None) is 2 sweeps up to this many finest
cells of one launch (worlds x slices x cells a slice), 1 beyond: a V-cycle on a grid this small is bound by its
passes' latency, so the second sweep (inside the finest level's packed-tile launch on CUDA) costs little and saves
about a V-cycle; on a larger one a sweep costs its bytes and saved none on the bench sequence (H100, 2026-12-22:
2.484 against 2.605 ms at 256 x 256 x 32 = 2.1 M cells, 6 against 7 V-cycles; 14.03 against 12.89 ms at
512 x 512 x 64 = 16.8 M cells, 7 V-cycles either way)."""
POISSON_ACCELERATIONS = ("gcr", "none")


@dataclass(frozen=True)
class PoissonConfig:
    """Poisson safety function h(x, y, theta) (paper section "Geometry-Aware Poisson Safety Function").

    The discrete system and the solvers are documented in :mod:`layered_safety.poisson`.
    """

    num_theta: int = 18
    """K, orientation slices theta_k = k P / K."""
    theta_period: float | None = None
    """P, radians: pi or 2 pi. None: pi for footprints symmetric under a half turn, else 2 pi."""
    forcing: str = "flux"
    """"flux": f = -dh0 P_free / A_free in free space and +dh0 P_obs / A_obs inside obstacles (mean outward
    flux dh0 per slice, so |grad h| ~ dh0 near obstacles); "constant": f = forcing_value free, -forcing_value inside."""
    dh0: float = 1.0
    """Target mean boundary slope of h for ``forcing="flux"`` (metres of h per metre), also the slope of the
    conservative answer outside the window."""
    forcing_value: float = -4.0
    """Free-space forcing for ``forcing="constant"``, 1/m (must be < 0)."""
    border: str = "dirichlet"
    """Window border: "dirichlet" (h = 0 half a cell outside the outermost cells: beyond the window is unknown)
    or "neumann" (zero normal derivative). A Neumann slice with no obstacle boundary falls back to Dirichlet."""
    tolerance: float = 1e-6
    """Stop when the relative residual ||b - A h||_2 / ||b||_2 of every world is at most this."""
    max_sweeps: int = 20000
    """Most fine-grid relaxation sweeps of one solve (SOR sweeps, or multigrid smoothing sweeps on the finest level)."""
    omega: float | None = None
    """SOR relaxation factor in (0, 2). None: 2 / (1 + sin(pi / max(nx, ny)))."""
    dhdt_time_constant: float | None = None
    """Time constant of a first-order low-pass on dh/dt, seconds (None or 0: off)."""
    solver: str = "multigrid"
    """"multigrid" (V-cycles with red-black Gauss-Seidel smoothing) or "sor" (red-black SOR, the reference)."""
    gradient_stencil: int = 1
    """Half-width of the central differences for dh/dx and dh/dy, cells."""
    check_every: int = 20
    """SOR sweeps between two residual checks."""
    pre_smooth: int | None = None
    """Multigrid pre-smoothing red-black Gauss-Seidel sweeps on the finest level. None: the default
    (``smoothing_for``): 1 on CUDA and on the CPU (with ``post_smooth``'s default V(1,2) on the finest level up to
    ``POST_SMOOTH_TWO_MAX_CELLS`` cells, V(1,1) beyond). Measured
    2026-12-13 on the bench sequence (20 k points): V(1,1) everywhere takes 8 V-cycles a frame instead of 6 and is
    faster than V(2,2) on CUDA (H100 frame graph 1.10 vs 1.12 ms at 120 x 120 x 18, 3.64 vs 3.89 ms at
    256 x 256 x 32, 19.2 vs 21.3 ms at 512 x 512 x 64); see ``coarse_pre_smooth`` for the levels below it."""
    post_smooth: int | None = None
    """Multigrid post-smoothing sweeps on the finest level. None: the default, on CUDA and on the CPU alike, 2 (V(1,2)
    on the finest level) where the finest level has at most ``POST_SMOOTH_TWO_MAX_CELLS`` cells in all (worlds x
    slices x cells: 120 x 120 x 18 and 256 x 256 x 32 for one world), else 1 (V(1,1); every size until 2026-12-22).
    The second post-smoothing sweep saves about a V-cycle where the
    coarse-grid correction leaves a rough error near the obstacles' cut cells (V-cycles to 1e-6 on the CPU,
    ``benchmarks/bench_poisson_cycles.py --smooth 1+1,1+2,2+1,2+2``, 2026-12-22; V(1,1) / V(1,2) / V(2,1) /
    V(2,2) on the finest level): the bench sequence at 120 x 120 x 18 7 (7-8) / 6 / 6 (6-7) / 6 warm, at
    256 x 256 x 32 7 (7-9) / 7 (6-7) / 7 (6-7) / 6 (6-7); the structured maps of ``tests/test_poisson.py`` at
    120 x 120 6-14 / 5-10 / 5-10 / 4-9 cold, the crowded random maps 7-9 / 6-7 / 6-7 / 5-6. Frame graphs on an H100
    (``benchmarks/ab_poisson_cuda.py``, each comparison in one call; the finest level by packed tiles where
    ``poisson.tile_side`` gives them): 0.739 against 0.810 ms warm and 0.882 against 0.864 ms cold at
    120 x 120 x 18 (6 / 7 V-cycles warm, 7 cold), 2.728 against 2.621 ms warm and 2.918 against 3.072 ms cold at
    256 x 256 x 32 (these with V(1,2) below the finest level too; with the default 2 + 2 there, 0.756 against 0.808 /
    0.814 ms warm and 0.823 against 0.865 ms cold at 120 x 120 x 18, 2.484 against 2.605 ms warm and 3.059 against
    3.072 ms cold at 256 x 256 x 32), but 14.03 against 12.89 ms at 512 x 512 x 64 (20 frames; 7 V-cycles either
    way, hence the cells' limit); V(2,2): 0.810, 2.661 / 2.894 (6 V-cycles), 14.27 ms. On the CPU (one thread,
    frames interleaved, 120 x 120 x 18): 58.0 / 61.4 against 60.0 / 62.7 ms. The cells counted are the batch's
    (``nworld`` worlds): 256 x 256 x 32 with 5 worlds or more takes V(1,1). For the former V(1,1) on the finest level
    with the default 2 + 2 below, give ``post_smooth=1, coarse_post_smooth=2`` (a count given for the finest level
    serves the levels below it too, see ``coarse_pre_smooth``)."""
    coarse_pre_smooth: int | None = None
    """Multigrid pre-smoothing sweeps on every level below the finest (the coarsest level gets its own SOR sweeps).
    None: the finest level's ``pre_smooth`` where it is given, else 2 (``smoothing_for``; on both devices since
    2026-12-22, before that the finest level's count on CUDA). More smoothing below the finest level makes the
    coarse-grid correction more accurate, and the correction is what thin walls and clutter test: on structured maps
    (a room, a maze, clutter; ``tests/test_poisson.py::structured_maps``) at 120 x 120, V(1,1) everywhere took up to
    23 V-cycles from cold on an H100 and 28 on the CPU (a room 22, 5 % clutter 23 / 28 with a point robot) against
    at most 14 with V(2,2) below (CPU and H100 alike, ``benchmarks/bench_poisson_cycles.py --scenes structured``), and on the bench sequence 7
    V-cycles a frame instead of 8. The time: on the CPU (interleaved frames, one thread, 2026-12-14) 49.1-49.4 ms
    against 50.8-51.0 ms for V(1,1) everywhere; on an H100 (frame graph, 2026-12-22, with the coarse levels from
    50 x 50 cells on packed tiles) 0.892 against 0.901 ms warm and 0.960 against 0.961 ms cold at 120 x 120 x 18,
    2.721 against 2.748 ms warm and 2.964 against 2.936 ms cold at 256 x 256 x 32, 13.16 against 13.40 ms at
    512 x 512 x 64 (benchmarks/RESULTS.md)."""
    coarse_post_smooth: int | None = None
    """Multigrid post-smoothing sweeps on every level below the finest. None: as ``coarse_pre_smooth`` (from
    ``post_smooth``)."""
    max_cycles: int = 200
    """Most multigrid V-cycles of one solve (``max_sweeps`` also applies)."""
    max_skipped_checks: int = 8
    """Multigrid: most V-cycles in a row whose convergence check (the residual norms, a pass over the finest grid)
    is skipped. At each check of a solve (the first one's reduction is from the initial residual), the residual's
    reduction per V-cycle since the previous check predicts how many more V-cycles the tolerance needs; the checks
    before the last of them are skipped (the reduction per cycle shrinks as a solve goes on, so the prediction errs
    towards checking early), at most twice the interval just measured and one cycle after the first check (a solve
    that stalls after a fast start still reaches its SOR fallback within three V-cycles). A solve still stops only at
    a check, on the residual of the h it returns. 0: check after every V-cycle."""
    min_coarse_cells: int = 4
    """Coarsening stops before a level would have fewer cells than this along x or y, or an odd count."""
    min_fraction: float = 1e-3
    """Shortley-Weller boundary fractions below this (in cells) pin the cell to h = 0."""
    clamp_cells: float = 2.0
    """The lifted signed clearance is exact within +-clamp_cells cells of the lifted obstacles' boundary and
    clamped to +-clamp_cells * resolution beyond (crossings and their normals only read the band)."""
    warm_start: bool = True
    """Start each solve from the previous solution shifted with the rolling window."""
    acceleration: str = "none"
    """Multigrid only: "none" (plain V-cycles) or "gcr" (restarted GCR(4), each iteration one V-cycle as
    preconditioner plus four launches and about 20 extra float64 passes over the finest grid; V-cycles to 1e-6
    measured on the CPU, 2026-12-13: bench sequence 6-7 -> 5-6, crowded 128 x 128 maps 6 -> 5, so it rarely pays
    since the coarse levels keep the fine domains (before that: 10-29 -> 8-9)); these with V(2,2), while under
    V(1,1) everywhere it saved none on the crowded map (7 V-cycles either way, H200, 2026-12-13)."""

    def __post_init__(self):
        _require(int(self.num_theta) == self.num_theta and self.num_theta >= 1,
                 f"PoissonConfig.num_theta must be an integer >= 1, got {self.num_theta!r}")
        object.__setattr__(self, "num_theta", int(self.num_theta))
        _require(self.theta_period is None or any(abs(self.theta_period - p) < 1e-9 for p in (math.pi, 2 * math.pi)),
                 f"PoissonConfig.theta_period must be None, pi or 2 pi, got {self.theta_period!r}")
        _require(self.forcing in POISSON_FORCINGS,
                 f"PoissonConfig.forcing must be one of {POISSON_FORCINGS}, got {self.forcing!r}")
        _require(math.isfinite(self.dh0) and self.dh0 > 0, f"PoissonConfig.dh0 must be > 0, got {self.dh0!r}")
        _require(math.isfinite(self.forcing_value) and self.forcing_value < 0,
                 f"PoissonConfig.forcing_value must be a finite number < 0, got {self.forcing_value!r}")
        _require(self.border in POISSON_BORDERS,
                 f"PoissonConfig.border must be one of {POISSON_BORDERS}, got {self.border!r}")
        _require(math.isfinite(self.tolerance) and 0 < self.tolerance < 1,
                 f"PoissonConfig.tolerance must lie in (0, 1), got {self.tolerance!r}")
        for name in ("max_sweeps", "check_every", "max_cycles", "gradient_stencil", "min_coarse_cells"):
            v = getattr(self, name)
            _require(int(v) == v and v >= 1, f"PoissonConfig.{name} must be an integer >= 1, got {v!r}")
        _require(int(self.max_skipped_checks) == self.max_skipped_checks and self.max_skipped_checks >= 0,
                 f"PoissonConfig.max_skipped_checks must be an integer >= 0, got {self.max_skipped_checks!r}")
        for name in ("pre_smooth", "post_smooth", "coarse_pre_smooth", "coarse_post_smooth"):
            v = getattr(self, name)
            _require(v is None or (int(v) == v and v >= 0),
                     f"PoissonConfig.{name} must be None or an integer >= 0, got {v!r}")
        _require(self.pre_smooth is None or self.post_smooth is None or self.pre_smooth + self.post_smooth >= 1,
                 "PoissonConfig: pre_smooth + post_smooth must be >= 1")
        below = self._coarse_counts_given()  # (a None left there takes the default, 2, never 0)
        _require(None in below or sum(below) >= 1,
                 "PoissonConfig: the levels below the finest would get no smoothing sweep (coarse_pre_smooth and "
                 "coarse_post_smooth, each taken from pre_smooth / post_smooth where left None, are both 0)")
        _require(self.omega is None or (math.isfinite(self.omega) and 0 < self.omega < 2),
                 f"PoissonConfig.omega must be None or lie in (0, 2), got {self.omega!r}")
        _require(self.dhdt_time_constant is None or (math.isfinite(self.dhdt_time_constant)
                                                     and self.dhdt_time_constant >= 0),
                 f"PoissonConfig.dhdt_time_constant must be None or >= 0 s, got {self.dhdt_time_constant!r}")
        _require(self.solver in POISSON_SOLVERS,
                 f"PoissonConfig.solver must be one of {POISSON_SOLVERS}, got {self.solver!r}")
        _require(self.acceleration in POISSON_ACCELERATIONS,
                 f"PoissonConfig.acceleration must be one of {POISSON_ACCELERATIONS}, got {self.acceleration!r}")
        _require(math.isfinite(self.min_fraction) and 0 < self.min_fraction < 0.5,
                 f"PoissonConfig.min_fraction must lie in (0, 0.5), got {self.min_fraction!r}")
        _require(math.isfinite(self.clamp_cells) and self.clamp_cells >= 2,
                 f"PoissonConfig.clamp_cells must be >= 2 cells, got {self.clamp_cells!r}")

    def replace(self, **changes) -> "PoissonConfig":
        return dataclasses.replace(self, **changes)

    def smoothing_for(self, is_cuda: bool, cells: int | None = None) -> "PoissonConfig":
        """This config with every smoothing count set (what a solver on that device runs;
        ``PoissonSafetyFunction.config``) for a finest level of ``cells`` cells in all (worlds x slices x cells a
        slice; None: a small one): ``pre_smooth`` left None takes 1, ``post_smooth`` 2 up to
        ``POST_SMOOTH_TWO_MAX_CELLS`` cells and 1 beyond; ``coarse_pre_smooth`` / ``coarse_post_smooth`` left None
        take the finest level's count where that was given, else 2. The same on both devices since 2026-12-22
        (``is_cuda`` is kept for callers; CUDA's coarse levels took the finest level's 1 before)."""
        pre = 1 if self.pre_smooth is None else self.pre_smooth
        post = self.post_smooth
        if post is None:
            post = 2 if cells is None or cells <= POST_SMOOTH_TWO_MAX_CELLS else 1
        coarse_pre, coarse_post = (c if c is not None else 2 for c in self._coarse_counts_given())
        return self.replace(pre_smooth=pre, post_smooth=post, coarse_pre_smooth=coarse_pre,
                            coarse_post_smooth=coarse_post)

    def _coarse_counts_given(self) -> tuple:
        """(pre, post) sweeps below the finest level as far as this config fixes them: ``coarse_pre_smooth`` /
        ``coarse_post_smooth``, or where left None the finest level's count if given (it serves the levels below it
        too), else None (the default, 2; ``smoothing_for``)."""
        return tuple(c if c is not None else f for c, f in ((self.coarse_pre_smooth, self.pre_smooth),
                                                           (self.coarse_post_smooth, self.post_smooth)))
