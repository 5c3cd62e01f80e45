"""The planar biped: dimensions, masses, servo limits (paper section II, VI).

The sagittal-plane model of the simplified Robo-Erectus has nine links: on
each side a foot plate, an ankle block, a shank and a thigh, plus the torso.
The ankle block is welded to its foot in the plane, so there are six actuated
pitch joints, ordered stance ankle, stance knee, stance hip, swing hip, swing
knee, swing ankle (``JOINT_NAMES``).  Every choice the paper leaves open is a
named field here; docs/model.md gives the reason for each default.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Self

import numpy as np

from edaq_jax._checks import FieldTypeError
from edaq_jax._pytree import pytree_dataclass

JOINT_NAMES = (
    "stance_ankle",
    "stance_knee",
    "stance_hip",
    "swing_hip",
    "swing_knee",
    "swing_ankle",
)
JOINT_KIND = ("ankle", "knee", "hip", "hip", "knee", "ankle")
NUM_JOINTS = 6

# 30 kg cm, the Robo-Erectus servo rating (paper section VI), in N m.
SERVO_TORQUE_LIMIT_NM = 30.0 * 9.80665e-2


def _is_concrete(x: Any) -> bool:
    """True for plain numbers and concrete arrays (not tracers or placeholders)."""
    if isinstance(x, bool):
        return False
    if isinstance(x, (int, float, np.floating, np.integer)):
        return True
    if isinstance(x, np.ndarray):
        return True
    try:
        import jax

        return isinstance(x, jax.Array) and not isinstance(x, jax.core.Tracer)
    except Exception:  # pragma: no cover - jax always importable here
        return False


def _leaf_type_error(value: Any) -> str | None:
    """Why ``value`` cannot be a numeric leaf of a robot, gait or weights object,
    or None if it can.

    Accepted: int and float (not bool), NumPy integer and float scalars and
    arrays, JAX arrays of those dtypes (a batch for a sweep), and anything
    being traced (a tracer is checked where it is concrete; validation never
    runs inside jit). Refused: bool (``True`` is not 1 kg), str, None,
    lists and other containers, complex numbers and arrays of other dtypes.
    """
    if isinstance(value, (bool, np.bool_)):
        return "a boolean is not a number here"
    if isinstance(value, (int, float, np.integer, np.floating)):
        return None
    if isinstance(value, (complex, np.complexfloating)):
        return "a complex number"
    try:
        import jax

        if isinstance(value, jax.core.Tracer):
            return None
        is_array = isinstance(value, (np.ndarray, jax.Array, jax.ShapeDtypeStruct))
    except Exception:  # pragma: no cover - jax always importable here
        is_array = isinstance(value, np.ndarray)
    if is_array:
        kind = np.dtype(value.dtype).kind
        return None if kind in "iuf" else f"an array of dtype {value.dtype}"
    return "no value" if value is None else f"a {type(value).__name__}"


def _check_leaf_types(cls_name: str, values: dict[str, Any]) -> None:
    """``FieldTypeError`` (a TypeError and a ValueError) naming the first field
    whose value is not a real number."""
    for field, value in values.items():
        why = _leaf_type_error(value)
        if why is not None:
            raise FieldTypeError(f"{cls_name}.{field} = {value!r}: must be a real number ({why})")


def _check_finite(cls_name: str, name: str, value: Any) -> float:
    v = float(np.asarray(value))
    if not math.isfinite(v):
        raise ValueError(f"{cls_name}.{name} = {v!r}: must be a finite number")
    return v


class FieldTable:
    """``paper()`` and ``from_dict()`` of the tables a problem is made of
    (BipedModel, GaitSpec, CostWeights): the paper's values are the defaults."""

    @classmethod
    def paper(cls) -> Self:
        """The paper's values (section VI) with the documented choices (docs/model.md)."""
        return cls()

    @classmethod
    def from_dict(cls, fields: dict[str, Any]) -> Self:
        """The paper's table overridden field by field; unknown names are refused."""
        return _from_dict(cls, cls.paper(), fields)


@pytree_dataclass
class BipedModel(FieldTable):
    """Robot parameters (SI units). Leaves are floats, so sweeps can vmap them.

    Every field must be a real, finite number (``FieldTypeError`` for a
    string, None, a bool or a complex; ``ValueError`` for NaN or inf); the
    lengths, masses, gravity and limits of ``_POSITIVE`` must be > 0, with
    no upper bound: the planar chain's equations hold at any scale, and a
    robot that cannot make the step (``thigh_length_m = 10``) shows as
    violated constraints, not as wrong numbers (docs/model.md, "Modelling
    choices"). The joint limits must lie in [-pi/2, pi/2 + 1] rad.

    Paper reference: section VI and Fig. 2.
    """

    heel_length_m: float = 0.05  # la: sole behind the ankle
    toe_length_m: float = 0.05  # lb: sole ahead of the ankle
    ankle_height_m: float = 0.04  # l2
    shank_length_m: float = 0.08  # l3
    thigh_length_m: float = 0.08  # l4
    torso_length_m: float = 0.20  # l5
    hip_width_m: float = 0.15  # lh, out of the sagittal plane: unused in the dynamics
    foot_mass_kg: float = 0.1  # m1
    ankle_mass_kg: float = 0.1  # m2
    shank_mass_kg: float = 0.2  # m3
    thigh_mass_kg: float = 0.2  # m4
    torso_mass_kg: float = 1.0  # m5
    gravity_m_s2: float = 9.81
    torque_limit_nm: float = SERVO_TORQUE_LIMIT_NM
    joint_speed_limit_rad_s: float = math.pi / 3.0 / 0.2  # 60 deg in 0.2 s
    friction_coefficient: float = 0.6
    ankle_lower_rad: float = -0.8
    ankle_upper_rad: float = 0.8
    knee_lower_rad: float = 0.0  # knees flex one way only
    knee_upper_rad: float = 1.4
    hip_lower_rad: float = -0.8
    hip_upper_rad: float = 0.8

    _POSITIVE = (
        "heel_length_m",
        "toe_length_m",
        "ankle_height_m",
        "shank_length_m",
        "thigh_length_m",
        "torso_length_m",
        "hip_width_m",
        "foot_mass_kg",
        "ankle_mass_kg",
        "shank_mass_kg",
        "thigh_mass_kg",
        "torso_mass_kg",
        "gravity_m_s2",
        "torque_limit_nm",
        "joint_speed_limit_rad_s",
        "friction_coefficient",
    )

    def __post_init__(self) -> None:
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        _check_leaf_types(type(self).__name__, values)
        if not all(_is_concrete(v) for v in values.values()):
            return  # traced or placeholder leaves: checked when built concretely
        if not all(np.ndim(v) == 0 for v in values.values()):
            return  # a batched model (a sweep over robots): validated lane by lane upstream
        name = type(self).__name__
        for field, value in values.items():
            v = _check_finite(name, field, value)
            if field in self._POSITIVE and not v > 0.0:
                raise ValueError(f"{name}.{field} = {v!r}: must be > 0")
        for kind in ("ankle", "knee", "hip"):
            lo = float(values[f"{kind}_lower_rad"])
            hi = float(values[f"{kind}_upper_rad"])
            if not lo < hi:
                raise ValueError(
                    f"{name}.{kind}_lower_rad = {lo!r} and {kind}_upper_rad = {hi!r}: "
                    "the lower joint limit must be below the upper one"
                )
            if not (-math.pi / 2 <= lo and hi <= math.pi / 2 + 1.0):
                raise ValueError(
                    f"{name}.{kind}_lower_rad/{kind}_upper_rad = ({lo!r}, {hi!r}): "
                    "joint limits must lie in [-pi/2, pi/2 + 1] rad"
                )

    # Derived quantities -------------------------------------------------

    @property
    def foot_length_m(self) -> float:
        """l1 = la + lb."""
        return self.heel_length_m + self.toe_length_m

    @property
    def leg_length_m(self) -> float:
        """Sole to hip with a straight leg: l2 + l3 + l4."""
        return self.ankle_height_m + self.shank_length_m + self.thigh_length_m

    @property
    def total_mass_kg(self) -> float:
        return (
            2.0 * (self.foot_mass_kg + self.ankle_mass_kg + self.shank_mass_kg + self.thigh_mass_kg)
            + self.torso_mass_kg
        )

    @property
    def joint_lower_rad(self) -> np.ndarray:
        """(6,) lower limits in ``JOINT_NAMES`` order."""
        return np.array([getattr(self, f"{k}_lower_rad") for k in JOINT_KIND], dtype=np.float64)

    @property
    def joint_upper_rad(self) -> np.ndarray:
        """(6,) upper limits in ``JOINT_NAMES`` order."""
        return np.array([getattr(self, f"{k}_upper_rad") for k in JOINT_KIND], dtype=np.float64)


def _from_dict(cls: type, base: Any, fields: dict[str, Any]) -> Any:
    if not isinstance(fields, dict):
        raise ValueError(f"{cls.__name__}: expected a table of fields, got {type(fields).__name__}")
    allowed = {f.name for f in dataclasses.fields(cls)}
    changes = {}
    for key, value in fields.items():
        if key not in allowed:
            raise ValueError(
                f"{cls.__name__}.{key}: unknown field; allowed: {', '.join(sorted(allowed))}"
            )
        changes[key] = value
    for f in dataclasses.fields(cls):
        if f.name in changes and not f.metadata.get("static", False):
            v = changes[f.name]
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise FieldTypeError(f"{cls.__name__}.{f.name} = {v!r}: must be a number")
            changes[f.name] = float(v)
    return dataclasses.replace(base, **changes)
