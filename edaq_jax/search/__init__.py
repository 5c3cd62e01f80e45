"""Searching over gaits: the fused run and everything built on it.

``fused`` (``optimize``: a strategy's whole run as one compiled loop),
``sweeps`` (many runs vmapped, sharded and chunked), ``processes`` (one sweep
over several processes), ``gradient`` (refine, the EDA -> gradient hybrid and
their budgets) and ``polish`` (SLSQP on the dense constraints).  This layer
may import ``biped``, ``strategies`` and ``io``; nothing below it imports it.
"""
