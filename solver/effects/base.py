"""What an effect unit is: one physical term beside the seed paper's model, in one place.

A unit (`Effect`) owns everything about its effect:

- its model-file keys (the `[effects]` table, `keys`) with their defaults (the nominal
  model) and their checks; effects that are other values of SPEC §1 parameters
  (gravity, cable stiffness, pretension, hole radius) have none, their values are the
  robot file's;
- its physics, as hooks of (robot `p`, the model's effect `values`, the configuration
  terms `geo`, the unit's own `state`), never the `Model` that holds it: how it changes
  the inputs (`inputs`: the length a cable really gets, the force the sensor really saw),
  the statics (`joint_terms`: a moment and its diagonal stiffness per joint; `span_law`:
  how the tension varies along a cable, span by span) and the energy (`energy`, for
  conservative terms);
- its state, when it has one (`new_state`, `advance`, `settle`): kept in a per-tick
  state object beside the immutable model (`solver.model.State`), never in the solver;
- what the compiled tick can take of it (`compiled_form`: a uniform joint spring, a
  tension factor along the cables; None: the numpy tick runs the model).

How the diagnosis fits a unit (parameters, bounds, the SPEC §7 report) is the
diagnosis' own: `solver.diagnosis.candidates`.

`Effects` is the immutable set of effect values a model runs (what a model file's
`[effects]` table holds), keyed by the units' keys; `UNITS` lists the registered units.
See docs/solver.md, "How to write an effect unit".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from ..params import RobotParams

if TYPE_CHECKING:
    from ..geometry import Geometry


@dataclass(frozen=True)
class SpanLaw:
    """How the tension varies along the cables: span i of cable j carries
    T_ij = T_j·factor_ij - shift_ij (factor, shift (n,4), None = 1 and 0) for actuator
    tensions T_j; dshift_ij = ∂shift_ij/∂T_j; and, when the stiffness is needed, the
    factor's derivative in O(n) generator form dlog = (lower, own), each (n,4):
    ∂ ln factor_ij/∂θ_m = lower_mj for m < i, own_ij for m = i, 0 for m > i (a span's
    factor depends on the joints up to its own)."""

    factor: np.ndarray | None = None
    shift: np.ndarray | None = None
    dshift: np.ndarray | None = None
    dlog: tuple[np.ndarray, np.ndarray] | None = None


@dataclass(frozen=True)
class CompiledForm:
    """What a unit's statics terms are in the forms the compiled tick (`solver.kernels`)
    folds into its loops: a linear spring -κ·θ_i of one stiffness κ (N·m/rad) at every
    joint (`joint_spring`), a span law T_ij = T_j·factor_ij whose factor does not depend
    on the tensions (`tension_factor`: `span_law` may then be called with T=None), and a
    span law whose shift is the same on every span of a cable, T_ij = T_j - shift_j(T_j)
    (`tension_offset`, lumped friction: `span_law` is called with the tick's tensions and
    the kernels take row 0 of its shift and ∂shift/∂T).  A unit without statics terms has
    the empty form `CompiledForm()`."""

    joint_spring: float = 0.0
    tension_factor: bool = False
    tension_offset: bool = False


class Effect:
    """An effect unit.  Subclasses set `name` and the hooks they need; the defaults are
    "no contribution"."""

    #: SPEC §7 effect name
    name: ClassVar[str]
    #: `[effects]` keys this unit owns and their nominal values
    keys: ClassVar[dict[str, Any]] = {}
    #: whether `inputs`, `joint_terms`, `span_law`, `energy` are used
    transforms_inputs: ClassVar[bool] = False
    has_joint_terms: ClassVar[bool] = False
    has_span_law: ClassVar[bool] = False
    stateful: ClassVar[bool] = False
    #: names of the state values a caller may give (`set_state`)
    state_keys: ClassVar[tuple[str, ...]] = ()
    #: whether the term derives from a potential (the solver's energy test relies on it)
    conservative: ClassVar[bool] = True
    #: whether `tension_reading` changes what the load cells read
    reads_tensions: ClassVar[bool] = False

    # -- values ----------------------------------------------------------------------------
    def check(self, key: str, value: Any) -> Any:
        """The value of `key` normalised (floats, tuples), or a ValueError saying why not."""
        return _non_negative(key, value)

    def active(self, values: Effects) -> bool:
        """True when the unit changes the model."""
        return any(key in values.values for key in self.keys)

    def validate(self, p: RobotParams, values: Effects) -> None:
        """ValueError when the values do not fit robot `p` (e.g. a list per joint)."""

    # -- physics: (robot p, the model's effect values, configuration terms, own state) ------
    def inputs(
        self, p: RobotParams, values: Effects, L: np.ndarray, F: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The inputs the robot really gets from recorded commands L (m) and force F (N)."""
        return L, F

    def joint_terms(
        self, p: RobotParams, values: Effects, geo: Geometry, state: Any, with_stiffness: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Extra joint moments (n,) N·m and the diagonal of their stiffness ∂M_i/∂θ_i (n,)
        N·m/rad (None unless `with_stiffness`)."""
        raise NotImplementedError

    def energy(self, p: RobotParams, values: Effects, geo: Geometry) -> float:
        """The term's potential energy (J) at `geo`, when conservative."""
        return 0.0

    def span_law(
        self, p: RobotParams, values: Effects, geo: Geometry, state: Any, T: np.ndarray | None,
        derivative: bool,
    ) -> SpanLaw | None:
        """How the unit changes the tension along the cables at `geo` in `state`, for
        actuator tensions T (4,) N (None only for a `tension_factor` form); the factor's
        θ-derivative (`SpanLaw.dlog`) when `derivative`."""
        return None

    def compiled_form(self, p: RobotParams, values: Effects) -> CompiledForm | None:
        """The unit's statics in the compiled tick's forms (`CompiledForm`), or None when
        they are beyond them (the estimator then runs the numpy tick).  Default: the empty
        form for a unit without statics terms, None for one with them."""
        return None if (self.has_joint_terms or self.has_span_law) else CompiledForm()

    def tension_reading(
        self, p: RobotParams, values: Effects, state: Any, T: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """What the load cells read (4,) N for actuator tensions T (4,) N, and its derivative
        ∂reading/∂T (4,)."""
        return T, np.ones(4)

    def plain(self, key: str, value: Any) -> Any:
        """`value` of `key` as plain TOML/JSON data (lists for vectors)."""
        return list(value) if isinstance(value, tuple) else value

    # -- state -----------------------------------------------------------------------------
    def new_state(self, p: RobotParams, values: Effects) -> Any:
        """The unit's state before the first tick."""
        return None

    def set_state(self, p: RobotParams, values: Effects, state: Any, key: str, value: Any) -> Any:
        """A new state: `state` with a caller's known value of `key` (e.g. friction's
        `slide`); `state` itself is left as it was (a snapshot may share it)."""
        raise ValueError(f"{self.name} has no state {key!r}")

    def follows_free_equilibrium(self, values: Effects) -> bool:
        """Whether the unit's state follows the model's equilibrium without the unit (then
        `advance` is given it: friction's slides follow the friction-free path)."""
        return False

    def advance(self, p: RobotParams, values: Effects, state: Any, L: np.ndarray,
                free: tuple[np.ndarray, np.ndarray] | None) -> None:
        """Update `state` in place for a new command L before the tick's solve; `free`: (θ
        (n,) rad, tensions (4,) N) of the equilibrium without the units that follow it, for L."""

    def settle(self, p: RobotParams, values: Effects, geo: Geometry, state: Any,
               tensions: np.ndarray) -> None:
        """Update `state` in place with the tick's equilibrium (configuration terms, tensions)."""

    def copy_state(self, state: Any) -> Any:
        """An independent copy of `state` (what a snapshot of the tick holds)."""
        return state



def _non_negative(key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise ValueError(f"{key} must be a number, got {value!r}")
    v = float(value)
    if not np.isfinite(v) or v < 0:
        raise ValueError(f"{key} must be finite and non-negative, got {v}")
    return v


def finite_vector(key: str, value: Any, size: int) -> tuple[float, ...]:
    """`value` as `size` finite floats, or a ValueError."""
    if isinstance(value, str | bytes) or not hasattr(value, "__len__"):
        raise ValueError(f"{key} must be {size} finite numbers, got {value!r}")
    try:
        vec = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{key} must be {size} finite numbers, got {value!r}") from None
    if len(vec) != size or not all(np.isfinite(vec)):
        raise ValueError(f"{key} must be {size} finite numbers, got {value!r}")
    return vec


#: the registered units
UNITS: list[Effect] = []


def register(unit: Effect) -> Effect:
    """Add a unit to the registry (its keys must be new)."""
    taken = {k for u in UNITS for k in u.keys}
    if taken & set(unit.keys) or any(u.name == unit.name for u in UNITS):
        raise ValueError(f"effect {unit.name!r} or one of its keys is registered already")
    UNITS.append(unit)
    _OWNERS.update(dict.fromkeys(unit.keys, unit))
    return unit


#: the unit owning each `[effects]` key
_OWNERS: dict[str, Effect] = {}


def unit_of_key(key: str) -> Effect:
    """The unit owning `[effects]` key `key`, or a ValueError naming the known keys."""
    unit = _OWNERS.get(key)
    if unit is None:
        raise ValueError(f"unknown effect {key!r}; known: {', '.join(_OWNERS)}")
    return unit


def _frozen(value: Any) -> Any:
    if isinstance(value, list | tuple | np.ndarray):
        return tuple(_frozen(v) for v in value)
    return value


class Effects:
    """The effect values a model runs, by `[effects]` key (SPEC §7 names); a key left out
    has its unit's nominal value.  Immutable; `Effects(joint_stiffness=0.02)`."""

    __slots__ = ("values",)
    values: dict[str, Any]

    def __init__(self, **values: Any) -> None:
        checked: dict[str, Any] = {}
        for key, value in values.items():
            unit = unit_of_key(key)
            v = _frozen(unit.check(key, value))
            if v != _frozen(unit.keys[key]):
                checked[key] = v
        object.__setattr__(self, "values", checked)

    def __getattr__(self, key: str) -> Any:
        if key.startswith("__"):
            raise AttributeError(key)
        unit = _OWNERS.get(key)
        if unit is None:
            raise AttributeError(key)
        return self.values.get(key, unit.keys[key])

    def __setattr__(self, key: str, value: Any) -> None:
        raise AttributeError("Effects is immutable; use replace()")

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Effects) and self.values == other.values

    def __hash__(self) -> int:
        return hash(tuple(sorted(self.values.items())))

    def __repr__(self) -> str:
        return "Effects(" + ", ".join(f"{k}={v!r}" for k, v in self.values.items()) + ")"

    def __reduce__(self) -> tuple[Any, ...]:
        return (_effects_from, (self.values,))

    def replace(self, **changes: Any) -> Effects:
        """A copy with some values changed."""
        return Effects(**{**self.values, **changes})

    @property
    def units(self) -> tuple[Effect, ...]:
        """The registered units these values switch on."""
        return tuple(u for u in UNITS if u.active(self))

    @property
    def is_nominal(self) -> bool:
        """True when no effect is switched on."""
        return not self.units

    def to_dict(self) -> dict[str, Any]:
        """The values of the units switched on (lists for vectors), for TOML and status."""
        active = {k for u in self.units for k in u.keys}
        return {k: unit_of_key(k).plain(k, v) for k, v in self.values.items() if k in active}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Effects:
        """Effects from a mapping of `[effects]` keys; unknown keys are an error."""
        return cls(**data)


def _effects_from(values: dict[str, Any]) -> Effects:
    return Effects(**values)
