"""Validated multi-loop scenarios: K SC³ loops (virtual users) in one cell, units in names.

One concept (hence its size): the validated scenario, its presets and its files.

A :class:`Scenario` holds the loops (each a :class:`~sc3env.config.LoopConfig` with its own
plant numbers, cycle, ``rho``, ``alpha``, powers and distances) and the cell: its total
bandwidth, the computing center's CPU (per loop or a shared pool), the channel model
(path loss, shadowing, small-scale fading, duplexing, mobility), the episode horizon, the
cost model and the observation options (``docs/model.md``).

Scenarios come from named presets (:data:`PRESETS`: ``paper``, ``default``, ``dense``),
from TOML or YAML files, or are built directly; :meth:`Scenario.load` accepts all three and
applies keyword overrides. Every field is validated on construction; a bad value raises
``ValueError`` naming the field and its allowed range.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
import tomllib
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sc3env.channel import CHANNEL_MODELS, DELAY_SPREAD_RANGE_S, TDL_PROFILES
from sc3env.config import LoopConfig, loop_array
from sc3env.control import Plant

__all__ = [
    "COST_MODES",
    "LOOP_FIELDS",
    "PRESETS",
    "Scenario",
    "ScenarioWarning",
    "default_loops",
    "load_plant",
    "register_cost_mode",
]

COST_MODES: dict[str, str] = {
    "stationary": "sc3env.costs:StationaryCost",
    "dynamic": "sc3env.costs:DynamicCost",
    "simulated": "sc3env.plant_sim.cost:SimulatedCostModel",
}
"""Cost models by name -> ``"module:Class"`` entry point (resolved lazily by the env).

``simulated`` runs a real quantized control loop per loop (``sc3env/plant_sim/``): the
measured cost of a linear plant with an actual code of at most ``D`` bits per cycle. A new
model is one line, ``register_cost_mode(name, "module:Class")`` or an entry here; the class
follows :class:`sc3env.costs.CostModel`."""

PATH_LOSS_MODELS = ("paper", "uma")
FADING_MODELS = ("none", "rayleigh", "rician")
DUPLEX_MODES = ("fdd", "tdd")
MOBILITY_MODELS = ("random_direction", "random_waypoint")
CPU_MODES = ("per_loop", "shared")
TIME_CONTROLS = ("closed_form", "action")

LOOP_FIELDS: tuple[str, ...] = (
    "power_ul_w",
    "power_dl_w",
    "noise_psd_dbm_per_hz",
    "carrier_hz",
    "distance_ul_m",
    "distance_dl_m",
    "cycle_s",
    "rho",
    "alpha_cycles_per_bit",
    "n_state",
    "log2_det_a",
    "lqr_scale",
    "lqr_floor",
)
"""Per-loop :class:`LoopConfig` fields that overrides may set (a scalar broadcasts to all
loops, a length-K sequence sets each). ``loop_cpu_hz`` sets each loop's ``cpu_hz``; the
loops' ``bandwidth_hz`` is always the cell's (:class:`Scenario` checks it)."""

# Distance factors applied, copy by copy, when n_loops cycles a preset's loop templates:
# copy c of template k sits at DISTANCE_FACTORS[c % 4] times the template's distances.
DISTANCE_FACTORS = (1.0, 0.7, 1.3, 0.85)


def register_cost_mode(name: str, entry_point: str) -> None:
    """Make ``cost_mode=name`` available; ``entry_point`` is ``"module:Class"``."""
    if not (isinstance(name, str) and name.isidentifier()):
        raise ValueError(f"cost mode name must be an identifier, got {name!r}")
    if not (isinstance(entry_point, str) and entry_point.count(":") == 1):
        raise ValueError(f"entry_point must be 'module:Class', got {entry_point!r}")
    COST_MODES[name] = entry_point


# -- field validation helpers --------------------------------------------------------------
def _number(name: str, value: Any, lo: float, hi: float, *, lo_open: bool = False) -> None:
    ok = isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool)
    ok = ok and math.isfinite(value) and (value > lo if lo_open else value >= lo) and value <= hi
    if not ok:
        left = "(" if lo_open else "["
        raise ValueError(f"{name} must be a number in {left}{lo}, {hi}], got {value!r}")


def _integer(name: str, value: Any, lo: int, hi: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not lo <= value <= hi:
        raise ValueError(f"{name} must be an integer in [{lo}, {hi}], got {value!r}")


def _choice(name: str, value: Any, allowed: Sequence[str]) -> None:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {list(allowed)}, got {value!r}")


@dataclass(frozen=True)
class Scenario:
    """K SC³ loops sharing one cell (``docs/model.md``, "Several loops in a cell").

    Loops keep their own plant numbers, cycle ``T_k``, ``rho_k``, ``alpha_k``, powers and
    distances; they share the cell's ``bandwidth_hz`` (``sum_k B_u,k + B_d,k <= B_max``) and,
    when ``cpu_mode == "shared"``, the computing center's ``cpu_hz`` (``sum_k f_k <= f_max``);
    with ``cpu_mode == "per_loop"`` each loop computes on its own ``LoopConfig.cpu_hz``.
    One env step is one SC³ cycle of every loop (loops with different ``cycle_s`` advance
    at different real-time rates; each loop's channel is correlated over its own cycle).
    """

    loops: tuple[LoopConfig, ...]
    """The loops (virtual users); each one's ``bandwidth_hz`` must equal the cell's."""
    bandwidth_hz: float = 200e3
    """Cell (or SC³ slice) bandwidth shared by all loops' UL and DL (Hz)."""
    cpu_mode: str = "per_loop"
    """``"per_loop"`` (each loop's ``cpu_hz``) or ``"shared"`` (one pool of ``cpu_hz``)."""
    cpu_hz: float = 4e9
    """Shared CPU pool of the computing center (cycles/s); used when ``cpu_mode="shared"``."""
    path_loss_model: str = "paper"
    """``"paper"`` (``32.4 + 20 log10 f_MHz + 20 log10 d_km``) or ``"uma"`` (TR 38.901 NLOS)."""
    shadowing_std_db: float = 8.0
    """Log-normal shadowing standard deviation (dB); 0 disables it."""
    shadowing_decorrelation_m: float = 50.0
    """Gudmundson decorrelation distance (m): shadowing varies only as users move."""
    fading: str = "rayleigh"
    """Small-scale fading: ``"none"``, ``"rayleigh"`` or ``"rician"`` (Gauss-Markov in time)."""
    rician_k_db: float = 6.0
    """Rician K factor (dB), LOS over diffuse power; used when ``fading="rician"``."""
    speed_m_per_s: float = 1.5
    """User speed (m/s): sets the Doppler ``f_D = v f_c / c`` and, with mobility, motion."""
    duplex: str = "fdd"
    """``"fdd"``: UL and DL fade independently; ``"tdd"``: reciprocal (the DL reuses the
    UL's small-scale fading and shadowing; path loss still from each link's distance)."""
    fading_block_cycles: int = 1
    """Small-scale fading is held for this many cycles (block fading); 1 = per cycle."""
    channel_model: str = "gauss_markov"
    """Small-scale fading backend: ``"gauss_markov"`` (AR(1) with the one-lag Jakes
    coefficient, ``fading`` and ``rician_k_db`` as above) or ``"tdl"`` (Sionna's TR 38.901
    TDL model, the ``sionna`` extra; Jakes' correlation at every lag; the profile sets the
    law: A-C Rayleigh, D/E Rician with the profile's K; ``docs/channels.md``)."""
    tdl_profile: str = "A"
    """TR 38.901 TDL delay profile, ``"A"`` .. ``"E"`` (``channel_model="tdl"``)."""
    delay_spread_s: float = 100e-9
    """RMS delay spread of the TDL profile (s); TR 38.901's "nominal" is 100 ns."""
    mobility: bool = False
    """Whether sensors and actuators move (changing distances and shadowing)."""
    mobility_model: str = "random_direction"
    """``"random_direction"`` or ``"random_waypoint"``, in the disc ``cell_radius_m``."""
    cell_radius_m: float = 1500.0
    """Radius of the disc around the computing center that mobile users stay in (m)."""
    min_distance_m: float = 20.0
    """Smallest distance to the computing center mobile users keep (m)."""
    turn_interval_s: float = 5.0
    """Random direction: mean time between heading changes (s)."""
    horizon: int = 200
    """Episode length in cycles (the env truncates itself there)."""
    cost_mode: str = "stationary"
    """Cost model name (:data:`COST_MODES`): ``"stationary"`` or ``"dynamic"``."""
    unstable_penalty: float = 100.0
    """Excess cost of an unstable loop-cycle in units of the loop's ``lqr_scale``."""
    csi_delay: int = 0
    """Age (cycles, 0..16) of the CSI the observation shows: 0 this cycle's gains."""
    csi_noise_std_db: float = 0.0
    """Standard deviation (dB) of Gaussian noise on the observed gains."""
    csi_estimation_nmse: float = 0.0
    """Normalized MSE in [0, 1) of an MMSE estimate of the diffuse fading (``docs/csi.md``)."""
    csi_history: int = 0
    """Observed gains of this many earlier cycles (0..16) appended to the observation."""
    csi_age_feature: bool | None = None
    """Append the CSI age block; ``None``: when any CSI setting above is not the default."""
    time_control: str = "closed_form"
    """``"closed_form"`` (Theorem 1 times) or ``"action"`` (the action carries time shares)."""
    name: str = "custom"
    """A label (the preset's name, or the file's stem)."""

    def __post_init__(self) -> None:
        loops = self.loops
        if isinstance(loops, LoopConfig):
            loops = (loops,)
        if not isinstance(loops, Sequence) or isinstance(loops, str):
            raise ValueError(f"loops must be a non-empty sequence of LoopConfig, got {loops!r}")
        loops = tuple(loops)
        if not loops or not all(isinstance(lp, LoopConfig) for lp in loops):
            raise ValueError("loops must be a non-empty sequence of LoopConfig (1 to 1024 loops)")
        if len(loops) > 1024:
            raise ValueError(f"loops must hold 1 to 1024 loops, got {len(loops)}")
        object.__setattr__(self, "loops", loops)
        _number("bandwidth_hz", self.bandwidth_hz, 1.0, 1e12)
        # One home for B_max: a loop's bandwidth_hz is the cell's (replace/resize/files
        # fill it in), so no consumer can read a stale per-loop value.
        for k, lp in enumerate(loops):
            if lp.bandwidth_hz != self.bandwidth_hz:
                raise ValueError(
                    f"loops[{k}].bandwidth_hz = {lp.bandwidth_hz!r} Hz disagrees with the "
                    f"cell's bandwidth_hz = {self.bandwidth_hz!r} Hz: a loop's bandwidth is "
                    "the cell's B_max (set them equal, or build the scenario with "
                    "Scenario.replace or a scenario file, which fill it in)"
                )
        _choice("cpu_mode", self.cpu_mode, CPU_MODES)
        _number("cpu_hz", self.cpu_hz, 1.0, 1e15)
        _choice("path_loss_model", self.path_loss_model, PATH_LOSS_MODELS)
        _number("shadowing_std_db", self.shadowing_std_db, 0.0, 30.0)
        _number("shadowing_decorrelation_m", self.shadowing_decorrelation_m, 0.0, 1e6, lo_open=True)
        _choice("fading", self.fading, FADING_MODELS)
        _number("rician_k_db", self.rician_k_db, -30.0, 40.0)
        _number("speed_m_per_s", self.speed_m_per_s, 0.0, 150.0)
        _choice("duplex", self.duplex, DUPLEX_MODES)
        _integer("fading_block_cycles", self.fading_block_cycles, 1, 1_000_000)
        _choice("channel_model", self.channel_model, CHANNEL_MODELS)
        _choice("tdl_profile", self.tdl_profile, TDL_PROFILES)
        _number("delay_spread_s", self.delay_spread_s, *DELAY_SPREAD_RANGE_S)
        if self.channel_model == "tdl" and self.fading == "none":
            raise ValueError(
                "fading must be 'rayleigh' or 'rician' with channel_model='tdl' (its profile "
                "sets the small-scale law), got 'none'"
            )
        if self.channel_model == "tdl" and self.fading_block_cycles != 1:
            raise ValueError(
                "fading_block_cycles must be 1 with channel_model='tdl', "
                f"got {self.fading_block_cycles!r}"
            )
        if not isinstance(self.mobility, bool | np.bool_):
            raise ValueError(f"mobility must be True or False, got {self.mobility!r}")
        _choice("mobility_model", self.mobility_model, MOBILITY_MODELS)
        _number("min_distance_m", self.min_distance_m, 0.0, 1e6, lo_open=True)
        _number("cell_radius_m", self.cell_radius_m, self.min_distance_m, 1e7, lo_open=True)
        _number("turn_interval_s", self.turn_interval_s, 0.0, 1e9, lo_open=True)
        _integer("horizon", self.horizon, 1, 100_000_000)
        _choice("cost_mode", self.cost_mode, tuple(COST_MODES))
        _number("unstable_penalty", self.unstable_penalty, 0.0, 1e12, lo_open=True)
        _integer("csi_delay", self.csi_delay, 0, 16)
        _number("csi_noise_std_db", self.csi_noise_std_db, 0.0, 30.0)
        _number("csi_estimation_nmse", self.csi_estimation_nmse, 0.0, 0.999)
        _integer("csi_history", self.csi_history, 0, 16)
        if self.csi_age_feature is not None and not isinstance(self.csi_age_feature, bool):
            raise ValueError(
                f"csi_age_feature must be None, True or False, got {self.csi_age_feature!r}"
            )
        _choice("time_control", self.time_control, TIME_CONTROLS)
        if not isinstance(self.name, str):
            raise ValueError(f"name must be a string, got {self.name!r}")
        if self.mobility:
            for field in ("distance_ul_m", "distance_dl_m"):
                d = np.array([getattr(lp, field) for lp in loops])
                if np.any(d < self.min_distance_m) or np.any(d > self.cell_radius_m):
                    raise ValueError(
                        f"{field} must lie in [min_distance_m, cell_radius_m] = "
                        f"[{self.min_distance_m}, {self.cell_radius_m}] m with mobility, "
                        f"got {d.tolist()}"
                    )

    # -- derived -------------------------------------------------------------------------
    @property
    def n_loops(self) -> int:
        return len(self.loops)

    @property
    def cpu_shared(self) -> bool:
        return self.cpu_mode == "shared"

    @functools.cached_property
    def effective_loops(self) -> tuple[LoopConfig, ...]:
        """The loops as the cell sees them: with a shared CPU, ``cpu_hz`` set to the pool's
        (the most a loop can get; a loop's own ``cpu_hz`` is its CPU in ``per_loop`` mode).
        Their ``bandwidth_hz`` is the cell's already. An outside allocator can pass these
        straight to :mod:`sc3env.cycle`."""
        if not self.cpu_shared:
            return self.loops
        f = float(self.cpu_hz)
        return tuple(lp if lp.cpu_hz == f else lp.replace(cpu_hz=f) for lp in self.loops)

    def loop_array(self, field: str) -> np.ndarray:
        """``(K,)`` float array of one per-loop field of :attr:`effective_loops`."""
        return loop_array(self.effective_loops, field)

    # -- building ------------------------------------------------------------------------
    def replace(self, **changes: Any) -> Scenario:
        """A validated copy with cell fields, per-loop fields and ``n_loops`` overridden.

        Keys: any :class:`Scenario` field; any of :data:`LOOP_FIELDS` or ``loop_cpu_hz``
        (a scalar for all loops or a length-K sequence); ``n_loops`` (:meth:`resize`, applied
        first); ``loops`` (LoopConfigs or dicts of LoopConfig fields).
        """
        changes = dict(changes)
        out = self
        n_loops = changes.pop("n_loops", None)
        if n_loops is not None:
            out = out.resize(
                n_loops,
                scale_resources="bandwidth_hz" not in changes and "cpu_hz" not in changes,
            )
        if "bandwidth_hz" in changes:
            out = out._with_bandwidth(changes.pop("bandwidth_hz"))
        if "loops" in changes:
            loops = _as_loops(changes.pop("loops"), bandwidth_hz=out.bandwidth_hz)
            out = dataclasses.replace(out, loops=loops)
        loop_changes = {k: changes.pop(k) for k in list(changes) if k in LOOP_FIELDS}
        if "loop_cpu_hz" in changes:
            loop_changes["cpu_hz"] = changes.pop("loop_cpu_hz")
        if loop_changes:
            out = dataclasses.replace(out, loops=_broadcast_loops(out.loops, loop_changes))
        cell = {f.name for f in dataclasses.fields(self)} - {"loops"}
        unknown = set(changes) - cell
        if unknown:
            raise ValueError(
                f"unknown scenario field(s) {sorted(unknown)}; allowed: n_loops, loops, "
                f"loop_cpu_hz, {', '.join(LOOP_FIELDS)}, {', '.join(sorted(cell))}"
            )
        return dataclasses.replace(out, **changes) if changes else out

    def _with_bandwidth(self, bandwidth_hz: Any) -> Scenario:
        """This scenario with the cell's ``B_max`` (and so every loop's) set to
        ``bandwidth_hz`` (validated)."""
        _number("bandwidth_hz", bandwidth_hz, 1.0, 1e12)
        bw = float(bandwidth_hz)
        loops = tuple(
            lp if lp.bandwidth_hz == bw else lp.replace(bandwidth_hz=bw) for lp in self.loops
        )
        return dataclasses.replace(self, loops=loops, bandwidth_hz=bw)

    def resize(self, n_loops: int, *, scale_resources: bool = True) -> Scenario:
        """``n_loops`` loops cycling this scenario's loops as templates, deterministically.

        Loop ``k`` copies template ``k % T``; copy ``c = k // T`` has its distances scaled by
        ``DISTANCE_FACTORS[c % 4]`` (1, 0.7, 1.3, 0.85; clipped into the mobility disc), so
        copies do not see identical channels on average. With ``scale_resources`` the cell's
        bandwidth and shared CPU scale by ``n_loops / T``, keeping the per-loop budget.
        """
        _integer("n_loops", n_loops, 1, 1024)
        t = self.n_loops
        if n_loops == t:
            return self
        loops = []
        lo, hi = self.min_distance_m, self.cell_radius_m
        for k in range(n_loops):
            base = self.loops[k % t]
            factor = DISTANCE_FACTORS[(k // t) % len(DISTANCE_FACTORS)]
            if factor != 1.0:
                du, dd = base.distance_ul_m * factor, base.distance_dl_m * factor
                if self.mobility:
                    du, dd = min(max(du, lo), hi), min(max(dd, lo), hi)
                base = base.replace(distance_ul_m=du, distance_dl_m=dd)
            loops.append(base)
        scale = n_loops / t if scale_resources else 1.0
        return dataclasses.replace(
            self, loops=tuple(loops), cpu_hz=self.cpu_hz * scale
        )._with_bandwidth(self.bandwidth_hz * scale)

    @classmethod
    def from_name(cls, name: str, /, **overrides: Any) -> Scenario:
        """A preset of :data:`PRESETS` by name, with overrides (see :meth:`replace`)."""
        if name not in PRESETS:
            raise ValueError(f"scenario must be one of {sorted(PRESETS)} or a file, got {name!r}")
        return PRESETS[name]().replace(**overrides)

    @classmethod
    def from_file(cls, path: str | Path, /, **overrides: Any) -> Scenario:
        """Load a ``.toml`` or ``.yaml``/``.yml`` file, then apply ``overrides``.

        The file is a mapping of :meth:`replace` keys, plus optional ``preset`` (the preset
        to start from; otherwise ``default``'s cell with the file's ``loops``) and ``loops``
        (a list of tables of :class:`LoopConfig` fields, missing ones taking the paper's
        values, with a :class:`ScenarioWarning` when ``n_state``/``log2_det_a`` are among
        them; ``plant`` gives a loop's matrices, inline or as a ``.npz``/``.json``/``.toml``
        file relative to the scenario file: see ``docs/scenarios.md``). Example (TOML)::

            preset = "default"
            n_loops = 8
            fading = "rician"
            rho = [0.005, 0.002, 0.02, 0.01, 0.005, 0.002, 0.02, 0.01]
        """
        path = Path(path)
        data = _read_mapping(path)
        preset = data.pop("preset", "default")
        data.setdefault("name", path.stem)
        try:
            if "loops" in data and "n_loops" in data:
                raise ValueError("give either loops or n_loops, not both")
            start = cls.from_name(preset)
            if "loops" in data:
                bw = data.get("bandwidth_hz", start.bandwidth_hz)
                data["loops"] = _as_loops(
                    data["loops"], path.parent, f"scenario file {path}: ", bandwidth_hz=bw
                )
            base = start.replace(**data)
        except ValueError as err:  # name the file: the message names the loop and field
            raise ValueError(f"scenario file {path}: {err}") from err
        return base.replace(**overrides)

    @classmethod
    def load(cls, spec: str | Path | Scenario, /, **overrides: Any) -> Scenario:
        """A :class:`Scenario` from a preset name, a file path or a Scenario, with overrides."""
        if isinstance(spec, Scenario):
            return spec.replace(**overrides)
        if isinstance(spec, Path) or (
            isinstance(spec, str) and spec not in PRESETS and Path(spec).suffix
        ):
            return cls.from_file(spec, **overrides)
        if isinstance(spec, str):
            return cls.from_name(spec, **overrides)
        raise ValueError(f"scenario must be a preset name, a file path or a Scenario, got {spec!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain numbers and strings (loops as dicts): what results files record."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["loops"] = [lp.to_dict() for lp in self.loops]
        return out


class ScenarioWarning(UserWarning):
    """A scenario that is valid but probably not what was meant (e.g. a loop taking the
    paper's plant numbers because its table left them out)."""


PLANT_KEYS = {"a": "A", "b": "B", "q": "Q", "r": "R", "sigma_v": "Sigma_v"}
"""Keys of a plant table or file (either spelling): ``x' = A x + B u + v``, weights Q, R,
noise covariance ``Sigma_v``."""

_CONTROL_FIELDS = ("n_state", "log2_det_a", "lqr_scale", "lqr_floor")


@functools.cache
def _yaml_loader() -> Any:
    """PyYAML's SafeLoader, but reading ``2e5`` and ``1e-3`` as floats (YAML 1.2 does;
    PyYAML's YAML 1.1 resolver wants a dot, ``2.0e+5``, and makes them strings)."""
    import re

    import yaml

    class Loader(yaml.SafeLoader):
        pass

    Loader.add_implicit_resolver(
        "tag:yaml.org,2002:float",
        re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
        list("-+0123456789"),
    )
    return Loader


def _read_mapping(path: Path, what: str = "scenario file") -> dict[str, Any]:
    """A TOML/YAML (plant files: also JSON) file's top-level mapping; ValueError naming the
    file otherwise."""
    suffix = path.suffix.lower()
    if suffix not in (".toml", ".yaml", ".yml") + ((".json",) if what == "plant file" else ()):
        raise ValueError(f"{what} must end in .toml, .yaml or .yml, got {path}")
    try:
        if suffix == ".toml":
            with path.open("rb") as fh:
                data = tomllib.load(fh)
        elif suffix == ".json":
            import json

            data = json.loads(path.read_text())
        else:
            import yaml

            with path.open() as fh:
                data = yaml.load(fh, Loader=_yaml_loader()) or {}  # a SafeLoader
    except FileNotFoundError:
        raise ValueError(f"{what} {path} does not exist") from None
    except OSError as err:
        raise ValueError(f"{what} {path}: cannot read it ({err})") from err
    except Exception as err:  # TOML/YAML/JSON syntax: one line naming the file
        msg = " ".join(str(err).split())
        raise ValueError(f"{what} {path}: not valid {suffix[1:].upper()}: {msg}") from err
    if not isinstance(data, Mapping):
        raise ValueError(f"{what} {path} must hold a mapping, got {type(data).__name__}")
    return dict(data)


def load_plant(spec: Any, base_dir: Path | None = None) -> Plant:
    """A :class:`~sc3env.control.Plant` from a table of matrices (keys :data:`PLANT_KEYS`)
    or the path of a ``.npz`` (no pickles), ``.json`` or ``.toml`` file holding them
    (relative paths are taken from ``base_dir``, the scenario file's folder)."""
    source = ""
    if isinstance(spec, str | Path):
        path = Path(spec)
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        source = f" in {path}"
        if path.suffix.lower() == ".npz":
            try:
                with np.load(path, allow_pickle=False) as npz:
                    spec = {k: npz[k] for k in npz.files}
            except (OSError, ValueError) as err:
                raise ValueError(f"plant file {path}: cannot read it ({err})") from err
        else:
            spec = _read_mapping(path, "plant file")
    if not isinstance(spec, Mapping):
        raise ValueError(f"plant must be a table of matrices or a file path, got {spec!r}")
    mats: dict[str, Any] = {}
    for key, value in spec.items():
        low = str(key).lower()
        if low not in PLANT_KEYS:
            raise ValueError(f"plant{source}: unknown key {key!r}; expected {list(PLANT_KEYS)}")
        mats[low] = np.asarray(value, dtype=float)
    missing = [PLANT_KEYS[k] for k in PLANT_KEYS if k not in mats]
    if missing:
        raise ValueError(f"plant{source}: missing matrices {missing}")
    try:
        return Plant(**mats)
    except ValueError as err:
        raise ValueError(f"plant{source}: {err}") from err


def _caller_level() -> int:
    """``stacklevel`` that points a warning at the first caller outside sc3env."""
    here = str(Path(__file__).parent)
    frame, level = sys._getframe(1), 1
    while frame is not None and frame.f_code.co_filename.startswith(here):
        frame, level = frame.f_back, level + 1
    return level


def _loop_from_table(
    item: Mapping[str, Any], index: int, base_dir: Path | None, source: str
) -> LoopConfig:
    fields = dict(item)
    if "plant" in fields:
        plant = load_plant(fields.pop("plant"), base_dir)
        loop = LoopConfig.paper(**fields).with_plant(plant)
        for name in _CONTROL_FIELDS:  # numbers the table gives must agree with its plant
            if name in fields and not math.isclose(
                float(fields[name]), float(getattr(loop, name)), rel_tol=1e-9, abs_tol=1e-12
            ):
                raise ValueError(
                    f"{name}={fields[name]!r} disagrees with the plant "
                    f"({getattr(loop, name)!r}); leave it out"
                )
        return loop
    missing = [name for name in ("n_state", "log2_det_a") if name not in fields]
    if missing:
        warnings.warn(
            f"{source}loops[{index}] gives no {' or '.join(missing)}: it takes the paper's "
            f"n_state=100, log2_det_a=50 (give them, or a plant)",
            ScenarioWarning,
            stacklevel=_caller_level(),
        )
    return LoopConfig.paper(**fields)


def _as_loops(
    value: Any,
    base_dir: Path | None = None,
    source: str = "",
    *,
    bandwidth_hz: Any = None,
) -> tuple[LoopConfig, ...]:
    """LoopConfigs from LoopConfigs or tables; a table without ``bandwidth_hz`` gets the
    cell's ``bandwidth_hz`` (a LoopConfig is kept as given: :class:`Scenario` checks it)."""
    if isinstance(value, LoopConfig | Mapping):
        value = [value]
    if not isinstance(value, Sequence) or isinstance(value, str) or not value:
        raise ValueError(
            f"loops must be a non-empty sequence of LoopConfig or dicts, got {value!r}"
        )
    out = []
    for i, item in enumerate(value):
        if isinstance(item, LoopConfig):
            out.append(item)
        elif isinstance(item, Mapping):
            if bandwidth_hz is not None and "bandwidth_hz" not in item:
                item = {**item, "bandwidth_hz": bandwidth_hz}
            try:
                out.append(_loop_from_table(item, i, base_dir, source))
            except ValueError as err:
                raise ValueError(f"loops[{i}]: {err}") from err
        else:
            raise ValueError(f"loops[{i}] must be a LoopConfig or a table, got {item!r}")
    return tuple(out)


def _broadcast_loops(
    loops: tuple[LoopConfig, ...], changes: Mapping[str, Any]
) -> tuple[LoopConfig, ...]:
    k = len(loops)
    per_loop: list[dict[str, Any]] = [{} for _ in range(k)]
    for field, value in changes.items():
        label = "loop_cpu_hz" if field == "cpu_hz" else field
        if isinstance(value, Sequence | np.ndarray) and not isinstance(value, str):
            values = list(np.asarray(value).tolist())
            if len(values) != k:
                raise ValueError(
                    f"{label} must be a scalar or a sequence of n_loops={k} values, "
                    f"got {len(values)}"
                )
        else:
            values = [value] * k
        for i, v in enumerate(values):
            per_loop[i][field] = v
    out = []
    for i, (lp, ch) in enumerate(zip(loops, per_loop, strict=True)):
        try:
            out.append(lp.replace(**ch))
        except ValueError as err:  # LoopConfig names the field; say which loop
            raise ValueError(f"per-loop field, loops[{i}]: {err}") from err
    return tuple(out)


# -- presets -------------------------------------------------------------------------------
def _lqr(n_state: int, scale: float) -> dict[str, float]:
    # Q = I, R = 0, B = I, Sigma_v = sigma^2 I: S = M = I, so n N(v) |det M|^(1/n) =
    # tr(Sigma_v S) = n sigma^2 (the paper's structure, note section 1).
    return {"n_state": n_state, "lqr_scale": scale, "lqr_floor": scale}


def default_loops() -> tuple[LoopConfig, ...]:
    """The ``default`` preset's four heterogeneous loops (see :func:`_default`)."""
    common = {"bandwidth_hz": 200e3, "carrier_hz": 2e9, "noise_psd_dbm_per_hz": -174.0}
    return (
        # Vision-guided arm: camera sensing (rho = 0.005), short links, fast cycle.
        LoopConfig(
            **common,
            **_lqr(40, 1.0),
            log2_det_a=24.0,
            cycle_s=0.010,
            rho=0.005,
            alpha_cycles_per_bit=20.0,
            cpu_hz=2e9,
            distance_ul_m=150.0,
            distance_dl_m=250.0,
            power_ul_w=0.1,
            power_dl_w=1.0,
        ),
        # Lidar AGV: heavy raw data (rho = 0.002), far away, important (scale 2).
        LoopConfig(
            **common,
            **_lqr(16, 2.0),
            log2_det_a=12.0,
            cycle_s=0.020,
            rho=0.002,
            alpha_cycles_per_bit=10.0,
            cpu_hz=1e9,
            distance_ul_m=800.0,
            distance_dl_m=600.0,
            power_ul_w=0.1,
            power_dl_w=1.0,
        ),
        # Drone attitude: light sensing (rho = 0.02), 5 ms cycle, very unstable per state.
        LoopConfig(
            **common,
            **_lqr(30, 0.5),
            log2_det_a=24.0,
            cycle_s=0.005,
            rho=0.02,
            alpha_cycles_per_bit=50.0,
            cpu_hz=2e9,
            distance_ul_m=400.0,
            distance_dl_m=300.0,
            power_ul_w=0.2,
            power_dl_w=0.5,
        ),
        # The paper's process loop (n = 100, log2|det A| = 50, rho = 0.01) at 1 km.
        LoopConfig(**common, **_lqr(100, 1.0), log2_det_a=50.0),
    )


def _paper() -> Scenario:
    """The paper's single loop (Section IV) on a static channel: 1 MHz, 1 GHz, 1 km, no
    fading, no shadowing, no mobility."""
    return Scenario(
        loops=(LoopConfig.paper(),),
        bandwidth_hz=1e6,
        cpu_mode="per_loop",
        cpu_hz=1e9,
        shadowing_std_db=0.0,
        fading="none",
        speed_m_per_s=0.0,
        name="paper",
    )


def _default() -> Scenario:
    """Four heterogeneous loops in a 200 kHz SC³ slice at 2 GHz: paper path loss, 8 dB
    log-normal shadowing (static unless users move), Rayleigh fading correlated over cycles
    at pedestrian speed (1.5 m/s: ``f_D = 10 Hz``), FDD, per-loop CPUs, horizon 200.

    Chosen so that allocation matters and excess costs at the optimum are O(0.1-10): the
    margins ``D - log2|det A|`` the cell affords are of order ``n/2`` bits. Measured in the
    env over 50 episodes (10 000 cycles, ``baselines.joint`` as the oracle on the true
    gains): the joint optimum's mean summed excess is 2.04 (per loop 0.28-0.61), the equal
    split of all 2K links' 62.9 (8.4% of its loop-cycles unstable), a 97% reduction; the
    joint optimum leaves some loop unstable in 0.07% of cycles (deep fades). Checked,
    on 3 episodes, in ``tests/test_scenario.py``."""
    return Scenario(loops=default_loops(), bandwidth_hz=200e3, cpu_hz=6e9, name="default")


def _dense() -> Scenario:
    """16 loops: the default's four templates cycled with distance factors (1, 0.7, 1.3,
    0.85), 800 kHz (the default's 50 kHz per loop)."""
    return dataclasses.replace(_default().resize(16), name="dense")


def _vehicular() -> Scenario:
    """Where planning matters (dynamic cost mode): the default's four loops on vehicles at
    10 m/s in a slice halved to 100 kHz. The speed sets a 67 Hz Doppler, so the fading of
    consecutive cycles is nearly independent (``|J0|`` of 0.08-0.38 over 5-20 ms cycles): deep
    fades last a cycle or a few. At 25 kHz a loop the cell affords margins
    ``D - log2|det A|`` of only a few bits, so each loop's entropy power shrinks by a factor
    near 1 per cycle and recovers slowly: bits sent in a good cycle keep paying for many
    cycles, which the myopic optimum ignores. The cap on the state sits at ``1e5 N(v)``
    (``unstable_penalty``), far above where the schemes' states go, so the cost is the
    recursion itself. Measured on 8 held-out seeds (``docs/sequential.md``): the
    clairvoyant bound is 7.7% below the myopic optimum (paired, ±2.8%, on the 7 seeds where
    it is certified tight), against 0.9% in ``default``."""
    return _default().replace(
        bandwidth_hz=100e3,
        speed_m_per_s=10.0,
        cost_mode="dynamic",
        unstable_penalty=1e5,
        name="vehicular",
    )


PRESETS: dict[str, Callable[[], Scenario]] = {
    "default": _default,
    "dense": _dense,
    "paper": _paper,
    "vehicular": _vehicular,
}
"""Preset factories by name."""
