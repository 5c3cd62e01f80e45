"""The physics: the robot, its gait and what a gait costs.

``model`` (links, masses, limits) -> ``gait`` (key poses to the periodic
spline) -> ``dynamics`` (single- and double-support inverse dynamics, ZMP)
-> ``cost`` (eq. (10), the constraints, the dense check) -> ``problem`` (the
three bundled as one pytree).  ``mjcf`` writes the robot as MuJoCo XML,
``planned`` evaluates the planned gait at any instant and ``simulate`` plays
it on the floating-base MuJoCo biped; ``reference_numpy`` is the independent
plain-NumPy implementation the tests check the JAX code against.  This layer
imports nothing from the rest of the package except the base modules
(``edaq_jax._pytree``, ``_json``).
"""
