"""Searching over gaits: the fused run and everything built on it.

``fused`` (``optimize``: a strategy's whole run as one compiled loop),
``sweeps`` (many runs vmapped, sharded and chunked), ``processes`` (one sweep
over several processes), ``gradient`` (refine, the EDA -> gradient hybrid and
their budgets), ``polish`` (SLSQP on the dense constraints), and the run of
``python -m edaq_jax.run``: ``run_plan`` (an invocation validated, sizes
estimated), ``runs`` (the chunked, checkpointed run) and ``run_phases`` (its
refinement and polish).  This layer may import ``biped``, ``strategies`` and
``io``; nothing below it imports it.
"""
