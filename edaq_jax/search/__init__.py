"""Searching over gaits: the fused run and everything built on it.

``fused`` (``optimize``: a strategy's whole run as one compiled loop);
``sweeps`` (many runs vmapped, sharded and chunked: the plan and the run),
with ``run_table`` (seeds x hyperparameters) and ``sweep_results`` (the
result, its file, merging); ``processes`` (one sweep over several
processes); ``gradient`` (the value-and-gradient kernels), ``refine``
(optax descent on the key poses) and ``hybrid`` (EDA_Q then refine, and the
budget in evaluation equivalents); ``polish`` (SLSQP on the dense
constraints); and the run of ``python -m edaq_jax.run``: ``run_plan`` (an
invocation validated, sizes estimated), ``runs`` (the chunked, checkpointed
run) and ``run_phases`` (its refinement and polish).  This layer may import
``biped``, ``strategies`` and ``io``; nothing below it imports it.
"""
