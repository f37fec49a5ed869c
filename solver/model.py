"""A model: the robot parameters and the effect units it runs, beside its per-tick state.

As in Pinocchio (an immutable `Model` beside a mutable `Data`): `Model(params, effects)`
is fixed for an estimator's life; `State` holds what changes from tick to tick (friction's
slide history), one part per stateful unit.  The statics (`solver.statics`) are
functions of (model, state, θ, inputs); the SQP sees only those.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .effects import NOMINAL, UNITS, CompiledForm, Effect, Effects, SpanLaw
from .geometry import Geometry
from .params import RobotParams


class Model:
    """Robot parameters and the effects they run with, sorted by what each unit changes."""

    __slots__ = ("compiled_form", "conservative", "effects", "free", "free_effects", "input_units",
                 "joint_units", "params", "reading_units", "span_units", "stateful")

    def __init__(self, params: RobotParams, effects: Effects = NOMINAL) -> None:
        active = effects.units
        for unit in active:
            unit.validate(params, effects)
        self.params = params
        self.effects = effects
        self.input_units: tuple[Effect, ...] = tuple(u for u in active if u.transforms_inputs)
        self.joint_units: tuple[Effect, ...] = tuple(u for u in active if u.has_joint_terms)
        self.span_units: tuple[Effect, ...] = tuple(u for u in active if u.has_span_law)
        self.reading_units: tuple[Effect, ...] = tuple(u for u in active if u.reads_tensions)
        #: stateful units switched on (their state is tracked tick by tick)
        self.stateful: tuple[Effect, ...] = tuple(u for u in active if u.stateful)
        self.conservative = all(u.conservative for u in active)
        #: the effects without the units whose state follows the equilibrium without them
        #: (None: no such unit); `State.advance` is given that equilibrium
        following = [u for u in self.stateful if u.follows_free_equilibrium(effects)]
        self.free_effects = effects.replace(**{k: v for u in following for k, v in u.keys.items()}) \
            if following else None
        #: the model with those effects (None: no such unit), whose equilibrium the tick
        #: tracks beside its own (`tick.TickState.free`)
        self.free = None if self.free_effects is None else Model(params, self.free_effects)
        #: the units' statics in the compiled tick's forms, summed (`CompiledForm`), or None
        #: when one of them is beyond the kernels
        self.compiled_form = _combined_forms([u.compiled_form(params, effects) for u in active])

    def __repr__(self) -> str:
        return f"Model({self.params!r}, {self.effects!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Model) and (self.params, self.effects) == (other.params, other.effects)

    def __hash__(self) -> int:
        return hash((self.params, self.effects))

    def inputs(self, L: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The cable lengths (m) and tip force (N) the robot really gets from the recorded
        command L and force reading F."""
        for unit in self.input_units:
            L, F = unit.inputs(self.params, self.effects, L, F)
        return L, F

    def joint_terms(
        self, geo: Geometry, state: State | None, with_stiffness: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The joint-term units' moments (n,) N·m at `geo` and (when `with_stiffness`) the
        diagonal of their stiffness (n,) N·m/rad, summed."""
        M = np.zeros(geo.theta.shape)
        diag = np.zeros(geo.theta.shape) if with_stiffness else None
        for u in self.joint_units:
            m, d = u.joint_terms(self.params, self.effects, geo, _part(state, u), with_stiffness)
            M += m
            if with_stiffness:
                diag += d
        return M, diag

    def energy(self, geo: Geometry) -> float:
        """The joint-term units' potential energy (J) at `geo`."""
        return sum((u.energy(self.params, self.effects, geo) for u in self.joint_units), 0.0)

    def tension_reading(self, T: np.ndarray, state: State | None) -> tuple[np.ndarray, np.ndarray]:
        """What the load cells read (4,) N for actuator tensions T (4,) N, and ∂reading/∂T (4,)
        (T and ones unless a unit changes the reading, e.g. a discovered load-cell offset)."""
        gain = np.ones(4)
        if state is None:
            return T, gain
        for u in self.reading_units:
            T, g = u.tension_reading(self.params, self.effects, _part(state, u), T)
            gain = gain * g
        return T, gain

    def span_law(
        self, geo: Geometry, state: State | None, T: np.ndarray | None, derivative: bool
    ) -> SpanLaw | None:
        """How the tension varies along the cables at the configuration `geo` for actuator
        tensions T (None: the actuator's everywhere).  The units' factors multiply, their
        log-derivatives add; their shifts add (each taken from T, to first order in the others)."""
        if not self.span_units or state is None:
            return None
        p, values = self.params, self.effects
        laws = [law for u in self.span_units
                if (law := u.span_law(p, values, geo, _part(state, u), T, derivative)) is not None]
        if len(laws) <= 1:
            return laws[0] if laws else None

        def total(values: list[np.ndarray | None], combine: Any) -> np.ndarray | None:
            given = [v for v in values if v is not None]
            return combine(given, axis=0) if given else None

        dlogs = [w.dlog for w in laws if w.dlog is not None]
        dlog = (sum(d[0] for d in dlogs), sum(d[1] for d in dlogs)) if dlogs else None
        return SpanLaw(total([w.factor for w in laws], np.prod), total([w.shift for w in laws], np.sum),
                       total([w.dshift for w in laws], np.sum), dlog)


def _combined_forms(forms: list[CompiledForm | None]) -> CompiledForm | None:
    if any(f is None for f in forms):
        return None
    return CompiledForm(sum(f.joint_spring for f in forms), any(f.tension_factor for f in forms),
                        any(f.tension_offset for f in forms))


def _part(state: State | None, unit: Effect) -> Any:
    """`unit`'s part of `state` (None without a state or for a stateless unit)."""
    return None if state is None else state.parts.get(unit.name)


class State:
    """The mutable per-tick state of a model's stateful units (`parts`, by unit name).

    Every registered stateful unit has a part, so a caller can give one (`set`) even when
    the unit is off; only the units switched on follow the ticks (`advance`, `settle`)."""

    __slots__ = ("model", "parts")

    def __init__(self, model: Model, **given: Any) -> None:
        self.model = model
        self.parts: dict[str, Any] = {u.name: u.new_state(model.params, model.effects)
                                      for u in UNITS if u.stateful}
        self.set(**given)

    def set(self, **given: Any) -> None:
        """Take a caller's known state values (e.g. `slide=` for friction); ValueError if a
        value is malformed or no unit has it."""
        for key, value in given.items():
            units = [u for u in UNITS if key in u.state_keys]  # e.g. every unit with a slide
            if not units:
                raise ValueError(f"no effect has a state {key!r}")
            for unit in units:
                self.parts[unit.name] = unit.set_state(self.model.params, self.model.effects,
                                                       self.parts[unit.name], key, value)

    def get(self, key: str) -> Any:
        """A state value by name (e.g. friction's `slide`)."""
        for part in self.parts.values():
            if hasattr(part, key):
                return getattr(part, key)
        raise KeyError(key)

    def advance(self, L: np.ndarray, free: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Follow a new command L (m) before the tick's solve; `free`: (θ, tensions) of the
        equilibrium of `Model.free_effects` for it, when the model has such units."""
        p, values = self.model.params, self.model.effects
        for unit in self.model.stateful:
            unit.advance(p, values, self.parts[unit.name], L, free)

    def settle(self, geo: Geometry, tensions: np.ndarray) -> None:
        """Take in the tick's equilibrium (its configuration terms and tensions)."""
        p, values = self.model.params, self.model.effects
        for unit in self.model.stateful:
            unit.settle(p, values, geo, self.parts[unit.name], tensions)

    def copy(self) -> State:
        """An independent copy (to restore after a rejected tick): the switched-on units'
        parts copied (`Effect.copy_state`), the others shared (`set` replaces a part, it
        never changes one in place)."""
        out = State.__new__(State)
        out.model = self.model
        out.parts = parts = dict(self.parts)
        for u in self.model.stateful:
            parts[u.name] = u.copy_state(parts[u.name])
        return out
