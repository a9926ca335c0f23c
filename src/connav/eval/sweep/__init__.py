"""The parts of a sweep, one module per concern: ``config`` (the grid and its validation),
``tasks`` (the grid's episodes and the scenes they run on), ``store`` (the SQLite results
file) and ``executors`` (serial, process pool, Ray). :mod:`connav.eval.runner` ties them
together (``run_sweep``) and re-exports their public names."""
