"""What lands on disk: atomic writes, exports (result tables, CSV, MJCF),
figures and the compilation cache.

This layer may import ``biped`` and ``strategies``; ``search`` and the
command line use it, never the other way round.
"""
