"""XLA:CPU's multi-output fusion, which ``import edaq_jax`` asks for where ``EDAQ_JAX_XLA_FLAGS=1``.

With it the fused gradient's reverse pass is one loop instead of about 85
(docs/performance.md, "Multi-output fusion").  Checked here: how the flag
is added to an environment (added, left alone, not asked for), and that a
process importing edaq_jax with the opt-in gets it from XLA, on a toy whose
expensive shared value XLA stores in a loop of its own without the flag
(two loops) and computes inside the one reduction loop with it.

Compiles: one toy program (20 x 64), here and in one subprocess (this file
run as a script).
"""

from __future__ import annotations

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import pytest
from jax import lax

import edaq_jax

FLAG = "--xla_backend_extra_options=xla_cpu_use_multi_output_fusion"


@pytest.mark.parametrize(
    ("environ", "expected"),
    [
        ({}, None),  # opt-in
        ({"EDAQ_JAX_XLA_FLAGS": "0"}, None),
        ({"EDAQ_JAX_XLA_FLAGS": "1"}, FLAG),
        (
            {"EDAQ_JAX_XLA_FLAGS": "1", "XLA_FLAGS": "--xla_force_host_platform_device_count=4"},
            f"--xla_force_host_platform_device_count=4 {FLAG}",
        ),
        # XLA keeps one value for the option: the user's stays.
        (
            {"EDAQ_JAX_XLA_FLAGS": "1", "XLA_FLAGS": "--xla_backend_extra_options=other"},
            "--xla_backend_extra_options=other",
        ),
        ({"EDAQ_JAX_XLA_FLAGS": "1", "XLA_FLAGS": FLAG}, FLAG),
    ],
)
def test_the_flag_is_added_once_where_asked_for(environ, expected):
    environ = dict(environ)
    edaq_jax._xla_cpu_flags(environ)
    assert environ.get("XLA_FLAGS") == expected


def _toy(x):
    a = jnp.sin(x) / (x + 1.0)  # an expensive value with several users
    ops = (a * a, a - x, a * 3.0)
    return lax.reduce(
        ops, (0.0,) * 3, lambda p, q: tuple(u + v for u, v in zip(p, q, strict=True)), (0,)
    )


def _toy_program() -> str:
    """The optimised HLO of ``_toy`` (this file run as a script prints it)."""
    return jax.jit(_toy).lower(jnp.ones((20, 64), jnp.float32)).compile().as_text()


def _loops(text: str) -> int:
    entry = text[text.index("\nENTRY") :]
    return entry.count(" fusion(")


def test_the_opt_in_gives_one_loop_where_the_default_gives_two():
    if jax.default_backend() != "cpu":
        pytest.skip("multi-output fusion is an XLA:CPU option")
    if FLAG not in os.environ.get("XLA_FLAGS", ""):
        assert _loops(_toy_program()) == 2  # the divide in a loop of its own
    # This file as a script, with the opt-in: edaq_jax is imported before XLA starts.
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["EDAQ_JAX_XLA_FLAGS"] = "1"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run(
        [sys.executable, os.path.abspath(__file__)],
        env=env,
        cwd=root,
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr
    assert _loops(out.stdout) == 1


if __name__ == "__main__":
    print(_toy_program())
