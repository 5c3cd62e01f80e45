"""Searching over gaits: the fused run and everything built on it.

``fused`` (``optimize``: a strategy's whole run as one compiled loop);
``sweeps`` (many runs vmapped, sharded and chunked: the plan and the run),
with ``sweep_table`` (seeds x hyperparameters) and ``sweep_results`` (the
result, its file, merging); ``processes`` (one sweep over several
processes); ``gradient`` (the value-and-gradient kernels), ``refine``
(optax descent on the key poses) and ``hybrid`` (EDA_Q then refine, and the
budget in evaluation equivalents); ``polish`` (SLSQP on the dense
constraints); and the run of ``python -m edaq_jax.run``: ``strategy_setup``
(the run's strategies built from its ``RunConfig``, and the settings they
use), ``preflight`` (an invocation validated, sizes estimated, before
anything is written), ``checkpointed`` (the chunked, checkpointed run) and
``finishing`` (its refinement and polish, after the generations); and
``overhead`` (the search's own work against the cost's, per strategy: the
bench's and experiments/search_overhead.py's measurement).  This layer may import
``biped``, ``strategies`` and ``io``; nothing below it imports it.
"""
