"""The ground the replay's biped walks on: flat, a slope or a staircase.

``Ground`` is the ground as data (its kind and sizes, its height at a point,
the pitch of a foot lying flat on it, what replay.json records) and
``parse_ground`` reads the replay's ``--ground`` text; ``edaq_jax.biped.mjcf``
writes it as MuJoCo geoms (``walking_mjcf(..., ground=)``).  Nothing here
imports MuJoCo or JAX.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

__all__ = [
    "GROUND_ALLOWED",
    "GROUND_KINDS",
    "MAX_SLOPE_DEG",
    "MAX_STEP_HEIGHT_M",
    "Ground",
    "parse_ground",
]

GROUND_KINDS = ("flat", "slope", "steps")
# Bounds of the ground options: a 2.2 kg robot on 10 cm feet; friction 0.6
# holds a foot on slopes up to 31 deg, and a 5 cm riser is a quarter of the leg.
MAX_SLOPE_DEG = 20.0
MAX_STEP_HEIGHT_M = 0.05
GROUND_ALLOWED = (
    f"flat, slope:DEG (|DEG| <= {MAX_SLOPE_DEG:g}, + uphill) or "
    f"steps:HEIGHT_M (|HEIGHT_M| <= {MAX_STEP_HEIGHT_M:g}, + up)"
)


@dataclasses.dataclass(frozen=True)
class Ground:
    """The ground the walking model stands on; the robot starts at the origin.

    Attributes:
      kind: "flat" (the plane z = 0), "slope" (a plane through the origin
        rising ``slope_deg`` in +x; negative: downhill) or "steps" (a
        staircase: tread 0 at z = 0 up to x = tread_m / 2, then treads
        ``tread_m`` long, each ``step_height_m`` above the one behind (negative:
        down), ``num_treads`` of them after tread 0, the last one reaching on).
      tread_m: a tread's length; the replay uses the gait's step length, so
        that a gait walked as planned puts each foothold mid-tread.
    """

    kind: str = "flat"
    slope_deg: float = 0.0
    step_height_m: float = 0.0
    tread_m: float = 0.15
    num_treads: int = 10

    def __post_init__(self) -> None:
        if self.kind not in GROUND_KINDS:
            raise ValueError(f"Ground.kind = {self.kind!r}: must be one of {GROUND_KINDS}")
        if not (math.isfinite(self.slope_deg) and abs(self.slope_deg) <= MAX_SLOPE_DEG):
            raise ValueError(
                f"Ground.slope_deg = {self.slope_deg!r}: must be in "
                f"[-{MAX_SLOPE_DEG:g}, {MAX_SLOPE_DEG:g}]"
            )
        h = self.step_height_m
        if not (math.isfinite(h) and abs(h) <= MAX_STEP_HEIGHT_M):
            raise ValueError(
                f"Ground.step_height_m = {h!r}: must be in "
                f"[-{MAX_STEP_HEIGHT_M:g}, {MAX_STEP_HEIGHT_M:g}]"
            )
        t = self.tread_m
        if isinstance(t, bool) or not isinstance(t, (int, float, np.integer, np.floating)):
            raise ValueError(f"Ground.tread_m = {t!r}: must be a number > 0")
        if not (math.isfinite(t) and t > 0.0):
            raise ValueError(f"Ground.tread_m = {t!r}: must be a finite number > 0")
        n = self.num_treads
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"Ground.num_treads = {n!r}: must be an integer >= 0")

    @classmethod
    def from_text(cls, text: str, *, tread_m: float = 0.15, num_treads: int = 10) -> Ground:
        """``flat``, ``slope:DEG`` or ``steps:HEIGHT_M`` (the replay's ``--ground``);
        a ``ValueError`` naming ``ground``, the text and what is allowed otherwise."""
        kind, value = parse_ground(text)
        if kind == "slope":
            return cls("slope", slope_deg=value, tread_m=tread_m, num_treads=num_treads)
        if kind == "steps":
            return cls("steps", step_height_m=value, tread_m=tread_m, num_treads=num_treads)
        return cls("flat", tread_m=tread_m, num_treads=num_treads)

    @property
    def foot_pitch_rad(self) -> float:
        """The MuJoCo pitch (rotation about +y) of a foot lying flat on the ground
        at the origin: a rotation about +y turns +x downward, so -slope."""
        return -math.radians(self.slope_deg) if self.kind == "slope" else 0.0

    def height_at(self, x_m: Any) -> Any:
        """The ground's height z (m) at horizontal position x (m); arrays too."""
        x = np.asarray(x_m, dtype=np.float64)
        if self.kind == "slope":
            z = x * math.tan(math.radians(self.slope_deg))
        elif self.kind == "steps":
            tread = np.clip(np.floor(x / self.tread_m + 0.5), 0, self.num_treads)
            z = tread * self.step_height_m
        else:
            z = np.zeros_like(x)
        return float(z) if z.ndim == 0 else z

    def as_dict(self) -> dict[str, Any]:
        """The fields replay.json records (only those that shape this kind)."""
        out: dict[str, Any] = {"kind": self.kind}
        if self.kind == "slope":
            out["slope_deg"] = float(self.slope_deg)
        if self.kind == "steps":
            out.update(
                step_height_m=float(self.step_height_m),
                tread_m=float(self.tread_m),
                num_treads=int(self.num_treads),
                first_edge_x_m=float(self.tread_m / 2.0),
            )
        return out


def parse_ground(text: Any) -> tuple[str, float]:
    """(kind, value) of a ground text: ("flat", 0), ("slope", DEG) or ("steps", HEIGHT_M).

    A ``ValueError`` in the library's form (``ground = 'x': must be ...``) names
    the text and what is allowed.
    """
    bad = ValueError(f"ground = {text!r}: must be {GROUND_ALLOWED}")
    if not isinstance(text, str):
        raise bad
    kind, _, value = text.strip().lower().partition(":")
    if kind == "flat" and not value:
        return "flat", 0.0
    if kind not in ("slope", "steps"):
        raise bad
    try:
        v = float(value)
    except ValueError:
        raise bad from None
    bound = MAX_SLOPE_DEG if kind == "slope" else MAX_STEP_HEIGHT_M
    if not (math.isfinite(v) and abs(v) <= bound):
        raise bad
    return kind, v
