"""What lands on disk, and what is read from it.

``config`` (bad input as ``ConfigError`` and the one config-file reader),
``run_settings`` (a run's ``RunConfig``, its presets, config and model
files), ``rundir`` (the output-folder rule: default, checks, manifest,
``--overwrite``, lock), ``checkpoints`` (a run's orbax steps, sealed and
checked), ``results`` (result.json and a run's files), ``atomic`` (the one
atomic writer), ``export`` (CSV, MJCF), ``figures`` (the paper's Figs. 4-7
of a run), ``gait_figure`` (stick figures), ``plotting`` (the drawing pieces
they share), ``replay_files`` (the MuJoCo replay's inputs and outputs),
``compile_cache``, ``stop`` (the safe points a signal waits for) and
``progress`` (the ticking line of a phase without a count).  This
layer may import ``biped`` and ``strategies``; ``search`` and the command
line use it, never the other way round.
"""
