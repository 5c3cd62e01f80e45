"""Multi-output fusion for XLA:CPU: on at ``import edaq_jax`` unless ``EDAQ_JAX_XLA_FLAGS=0``.

With it the fused gradient's reverse pass is one loop instead of about 85
(docs/performance.md, "Multi-output fusion").  Checked here: how the flag
is added to an environment (added, left alone, turned off), and that a
process importing edaq_jax gets it from XLA by default and not with
``EDAQ_JAX_XLA_FLAGS=0``, on a toy whose expensive shared value XLA stores
in a loop of its own without the flag (two loops) and computes inside the
one reduction loop with it.

Compiles: one toy program (20 x 64) in each of two subprocesses (this file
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
        ({}, FLAG),  # the default
        ({"EDAQ_JAX_XLA_FLAGS": "0"}, None),
        ({"EDAQ_JAX_XLA_FLAGS": "0", "XLA_FLAGS": "--xla_cpu_foo"}, "--xla_cpu_foo"),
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


def _script_loops(setting: str | None) -> int:
    """Loops of the toy in this file run as a script, ``EDAQ_JAX_XLA_FLAGS`` set or not."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "EDAQ_JAX_XLA_FLAGS")}
    if setting is not None:
        env["EDAQ_JAX_XLA_FLAGS"] = setting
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
    return _loops(out.stdout)


def test_the_default_gives_one_loop_where_turning_it_off_gives_two():
    if jax.default_backend() != "cpu":
        pytest.skip("multi-output fusion is an XLA:CPU option")
    # edaq_jax is imported before XLA starts in the script, and in this
    # process (the suite runs with the default unless told otherwise).
    if os.environ.get("EDAQ_JAX_XLA_FLAGS") != "0":
        assert _loops(_toy_program()) == 1
    assert _script_loops(None) == 1
    assert _script_loops("0") == 2  # the divide in a loop of its own


if __name__ == "__main__":
    print(_toy_program())
