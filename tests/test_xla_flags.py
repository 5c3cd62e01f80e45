"""XLA:CPU's multi-output fusion, which ``import edaq_jax`` asks for in ``XLA_FLAGS``.

With it the fused gradient's reverse pass is one loop instead of about 85
(docs/performance.md, "Multi-output fusion").  Checked here: how the flag
is added to an environment (added, left alone, opted out of), and that this
test process's XLA honours it, on a toy whose expensive shared value XLA
stores in a loop of its own without the flag (two loops) and computes
inside the one reduction loop with it.

Compiles: one toy program (20 x 64).
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import pytest
from jax import lax

import edaq_jax

FLAG = "--xla_backend_extra_options=xla_cpu_use_multi_output_fusion"


@pytest.mark.parametrize(
    ("environ", "expected"),
    [
        ({}, FLAG),
        (
            {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"},
            f"--xla_force_host_platform_device_count=4 {FLAG}",
        ),
        # XLA keeps one value for the option: the user's stays.
        ({"XLA_FLAGS": "--xla_backend_extra_options=other"}, "--xla_backend_extra_options=other"),
        ({"EDAQ_JAX_XLA_FLAGS": "0"}, None),
        ({"XLA_FLAGS": FLAG}, FLAG),
    ],
)
def test_the_flag_is_added_once_unless_opted_out(environ, expected):
    environ = dict(environ)
    edaq_jax._xla_cpu_flags(environ)
    assert environ.get("XLA_FLAGS") == expected


def _toy(x):
    a = jnp.sin(x) / (x + 1.0)  # an expensive value with several users
    ops = (a * a, a - x, a * 3.0)
    return lax.reduce(
        ops, (0.0,) * 3, lambda p, q: tuple(u + v for u, v in zip(p, q, strict=True)), (0,)
    )


def test_this_process_compiles_with_multi_output_fusion():
    if os.environ.get("EDAQ_JAX_XLA_FLAGS") == "0" or jax.default_backend() != "cpu":
        pytest.skip("multi-output fusion opted out of, or not XLA:CPU")
    assert FLAG in os.environ["XLA_FLAGS"]
    text = jax.jit(_toy).lower(jnp.ones((20, 64), jnp.float32)).compile().as_text()
    entry = text[text.index("\nENTRY") :]
    assert entry.count(" fusion(") == 1  # 2 without the flag: the divide in its own loop
