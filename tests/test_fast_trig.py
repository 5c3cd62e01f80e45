"""``GaitSpec.trig = "polynomial"``: the opt-in vectorised sin and cos of the cost.

The polynomial against float64 NumPy, its derivative rule, the polynomial
mode's costs and gradients against the default (libm) mode's, the switch
compiling a new program, and bad values refused in Python, in a model file
and in the run CLI's.
"""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from edaq_jax import run
from edaq_jax.biped import cost as cost_module
from edaq_jax.biped._linalg import (
    TRIG,
    plain_sincos,
    poly_sincos,
    stored_poly_sincos,
    stored_sincos,
    trig_sincos,
)
from edaq_jax.biped.gait import GaitSpec
from edaq_jax.biped.problem import GaitProblem, gait_report, population_cost_and_aux
from edaq_jax.cli.bench_tool import _gaits
from edaq_jax.io.run_settings import RunConfig, build_problem, load_model_file
from edaq_jax.search.gradient import _fused_value_and_grad, population_value_and_grad

# The polynomial's error against the exact values over |t| <= 40 rad (the
# bodies' angles reach 38): measured 9.2e-8 (libm's sincosf: 3.3e-8); the
# bound is Cephes' minimax error plus the float32 rounding of the reduced
# argument, which grows with |t| (|t| ulp(40) / 2 ~ 1.9e-6 relative to t, but
# the three-part reduction keeps r to about 1 ulp of r).
SINCOS_ATOL = 1.5e-7  # float32: Cephes' polynomial + reduction rounding
# Costs, polynomial against libm mode: both are float32 computations of the
# same cost that differ only in the last bits of 12 sines and cosines per
# sample; measured at most 2.6e-5 relative over the bench's 4,096 gaits
# (docs/performance.md; 6.5e-7 over 256 here), through cancellations in the
# double-support solve.  1e-4 leaves room for other gaits.
COST_RTOL = 1e-4  # float32 rounding, amplified by the double-support solve
# The polynomial mode's gradient against central differences of its own
# cost along one random unit direction per gait, step 1e-3 rad: the error
# relative to |grad| |step| is the costs' float32 rounding over the step
# (costs up to 1e7, rounding about 1e-6 relative) plus the O(step^2)
# truncation and the squared hinges' jumps of curvature (C1 cost).
FD_STEP_RAD = 1e-3
FD_RTOL = 1e-2  # float32 cost over a 1e-3 rad step; a wrong rule is off by O(1)

POPULATION = 16


@pytest.fixture(scope="module")
def problems() -> tuple[GaitProblem, GaitProblem]:
    libm = GaitProblem.paper()
    return libm, libm.replace(gait=libm.gait.replace(trig="polynomial"))


@pytest.fixture(scope="module")
def gaits(problems) -> jax.Array:
    return _gaits(problems[0], POPULATION, jnp.float32)


def test_polynomial_against_float64_numpy() -> None:
    t = np.linspace(-40.0, 40.0, 400_001).astype(np.float32)
    s, c = jax.jit(poly_sincos)(jnp.asarray(t))
    assert s.dtype == c.dtype == jnp.float32
    exact = t.astype(np.float64)
    np.testing.assert_allclose(np.asarray(s, np.float64), np.sin(exact), rtol=0, atol=SINCOS_ATOL)
    np.testing.assert_allclose(np.asarray(c, np.float64), np.cos(exact), rtol=0, atol=SINCOS_ATOL)
    # The quadrant boundaries, where the reduction picks the neighbouring k.
    k = np.arange(-25, 26, dtype=np.float64)
    edges = (k * np.pi / 2 + np.pi / 4).astype(np.float32)
    edges = np.concatenate([np.nextafter(edges, -np.inf), edges, np.nextafter(edges, np.inf)])
    s, c = jax.jit(poly_sincos)(jnp.asarray(edges))
    exact = edges.astype(np.float64)
    np.testing.assert_allclose(np.asarray(s, np.float64), np.sin(exact), rtol=0, atol=SINCOS_ATOL)
    np.testing.assert_allclose(np.asarray(c, np.float64), np.cos(exact), rtol=0, atol=SINCOS_ATOL)


def test_polynomial_derivative_rule() -> None:
    t = jnp.linspace(-40.0, 40.0, 1001, dtype=jnp.float32)
    dt = jnp.full_like(t, 0.5)
    for fn in (poly_sincos, stored_poly_sincos):
        (s, c), (ds, dc) = jax.jvp(fn, (t,), (dt,))
        # Exactly the rule's products of the same values (no second evaluation).
        np.testing.assert_array_equal(ds, c * dt)
        np.testing.assert_array_equal(dc, -s * dt)
        grad = jax.grad(lambda t, fn=fn: jnp.sum(fn(t)[0] + 2.0 * fn(t)[1]))(t)
        np.testing.assert_array_equal(grad, c - 2.0 * s)
        # Stored or not: the same values.
        np.testing.assert_array_equal(jnp.stack(fn(t)), jnp.stack(poly_sincos(t)))
        # Second derivatives (a Hessian-vector product's): d2 sin = -sin, d2 cos = -cos.
        second = jax.grad(lambda t, fn=fn: jnp.sum(jax.grad(lambda u: jnp.sum(fn(u)[0]))(t)))(t)
        np.testing.assert_array_equal(second, -s)


def test_float64_falls_back_to_libm(x64: None) -> None:
    t = jnp.linspace(-40.0, 40.0, 1001, dtype=jnp.float64)
    np.testing.assert_array_equal(jnp.stack(poly_sincos(t)), jnp.stack(plain_sincos(t)))
    np.testing.assert_array_equal(jnp.stack(stored_poly_sincos(t)), jnp.stack(stored_sincos(t)))
    _, (ds, _) = jax.jvp(poly_sincos, (t,), (jnp.ones_like(t),))
    np.testing.assert_array_equal(ds, jnp.cos(t))


def test_trig_sincos_names() -> None:
    assert TRIG == ("libm", "polynomial")
    assert trig_sincos("libm") is plain_sincos
    assert trig_sincos("libm", stored_values=True) is stored_sincos
    assert trig_sincos("polynomial") is poly_sincos
    assert trig_sincos("polynomial", stored_values=True) is stored_poly_sincos
    with pytest.raises(
        ValueError, match=r"GaitSpec.trig = 'fast': must be one of libm, polynomial"
    ):
        trig_sincos("fast")


def _trig_primitives(fn, *args) -> set[str]:
    """The sin and cos primitives in ``fn``'s jaxpr, nested ones included."""
    # An equation "name:f32[20] = sin[accuracy=None] a" (a variable may be named cos).
    return set(re.findall(r"= (sin|cos)[\[ ]", str(jax.make_jaxpr(fn)(*args))))


def test_polynomial_costs_against_libm(problems, gaits) -> None:
    libm, poly = problems
    a_cost, a_aux = libm.population_cost_and_aux(gaits)
    b_cost, b_aux = poly.population_cost_and_aux(gaits)
    np.testing.assert_allclose(b_cost, a_cost, rtol=COST_RTOL)
    np.testing.assert_array_equal(b_aux["feasible"], a_aux["feasible"])
    scale = np.max(np.abs(a_aux["key_pose_torque_nm"]))
    np.testing.assert_allclose(
        b_aux["key_pose_torque_nm"], a_aux["key_pose_torque_nm"], rtol=0, atol=COST_RTOL * scale
    )
    # The switch compiles a new program: the costs differ at rounding (a
    # stale program would give the libm bits), and switching back gives the
    # libm bits again.
    assert not np.array_equal(np.asarray(a_cost), np.asarray(b_cost))
    back = poly.replace(gait=poly.gait.replace(trig="libm"))
    assert back == libm
    np.testing.assert_array_equal(back.population_cost_and_aux(gaits)[0], a_cost)
    np.testing.assert_array_equal(poly.population_cost_and_aux(gaits)[0], b_cost)


def test_every_cost_path_honours_the_option(problems, gaits) -> None:
    """No sin or cos primitive is left where the cost is evaluated (traced, not compiled).

    Every cost path reaches the sines through ``gait_terms``,
    ``strike_impact`` and ``strike_sole_x``, which read ``GaitSpec.trig``
    unless given a ``sincos``: the report (``evaluate_gait``: the single-gait
    cost, the dense check with ``strike_sole_x``, the impact; and so the
    population pass's derivative rule and the polish, which call it or
    ``gait_terms`` as it does), the population pass, and the fused gradient,
    the one caller that passes its own (the stored variant).
    """
    libm, poly = problems
    x, batch = gaits[0], gaits[:2]

    paths = {
        "report": lambda p: gait_report(p, x).cost,
        "population": lambda p: population_cost_and_aux(p, batch),
        "impact": lambda p: cost_module.strike_impact(p.model, p.gait, x[..., None]),
        "fused gradient": lambda p: _fused_value_and_grad(p, batch),
    }
    for name, fn in paths.items():
        assert _trig_primitives(fn, libm) == {"sin", "cos"}, name
        assert _trig_primitives(fn, poly) == set(), name


def test_polynomial_gradient_against_central_differences(problems, gaits) -> None:
    """The fused gradient of the polynomial mode along a random direction per gait."""
    _, poly = problems
    cost, grad = population_value_and_grad(poly, gaits)
    np.testing.assert_allclose(cost, poly.population_cost_and_aux(gaits)[0], rtol=COST_RTOL)
    direction = np.random.default_rng(0).normal(size=gaits.shape).astype(np.float32)
    step = FD_STEP_RAD * direction / np.linalg.norm(direction, axis=(1, 2), keepdims=True)
    plus, minus = gaits + step, gaits - step
    realised = np.asarray(plus, np.float64) - np.asarray(minus, np.float64)  # after rounding
    # The same compiled program as the cost test's (same shapes).
    f_plus, f_minus = (
        np.asarray(poly.population_cost_and_aux(x)[0], np.float64) for x in (plus, minus)
    )
    g = np.asarray(grad, np.float64)
    slope = np.sum(g * realised, axis=(1, 2))
    err = np.abs((f_plus - f_minus) - slope) / (np.linalg.norm(g, axis=(1, 2)) * FD_STEP_RAD * 2)
    assert np.max(err) <= FD_RTOL, err


@pytest.mark.parametrize("value", ["fast", "LIBM", 1, None])
def test_bad_values_refused(value) -> None:
    with pytest.raises(ValueError) as info:
        GaitSpec(trig=value)
    assert str(info.value) == (f"GaitSpec.trig = {value!r}: must be one of libm, polynomial")


def test_model_file_sets_the_option(tmp_path) -> None:
    model = tmp_path / "robot.toml"
    model.write_text('[gait]\ntrig = "polynomial"\n')
    tables = load_model_file(model)
    assert build_problem(RunConfig(robot=tables)).gait.trig == "polynomial"


def test_bad_model_file_value(tmp_path, capsys) -> None:
    # The run CLI reads model files; the sweep CLI runs the paper problem (no
    # --model), so the option is not on it.
    model = tmp_path / "robot.toml"
    model.write_text('[gait]\ntrig = "fast"\n')
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as info:
        run.main(["--model", str(model), "--out", str(out)])
    assert info.value.code == 2
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert "error: gait.trig" in lines[0], lines[0]
    assert "fast" in lines[0] and "libm, polynomial" in lines[0], lines[0]
    assert not out.exists()
