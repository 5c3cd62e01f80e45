"""Shared command-line plumbing and the bodies of the command-line tools.

The modules ``edaq_jax.run``, ``edaq_jax.sweep``, ``edaq_jax.bench`` and
``edaq_jax.replay`` are the commands (``python -m edaq_jax.<tool>``); the
one-line error, the exit codes, the file-system error line and the signal
handling they share live in ``common``. ``summary`` prints a run's closing
table; ``sweep_spec`` (flags, config file, plan), ``sweep_folder`` (the
output folder), ``sweep_outputs`` (tables and figures), ``sweep_processes``
(many processes) and ``sweep_tool`` (the command's body) are the sweep's;
``bench_tool`` and ``replay_tool`` are the bodies of the bench and the
replay.  Nothing in ``biped``, ``strategies``, ``search`` or ``io`` imports
this package.
"""
