"""Shared command-line plumbing and the bodies of the command-line tools.

The modules ``edaq_jax.run``, ``edaq_jax.sweep``, ``edaq_jax.bench`` and
``edaq_jax.replay`` are the commands (``python -m edaq_jax.<tool>``); the
one-line error, the exit codes and the signal handling they share live in
``common``.  Nothing in ``biped``, ``strategies``, ``search`` or ``io``
imports this package.
"""
