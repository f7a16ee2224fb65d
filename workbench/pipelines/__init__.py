"""Methods: a choice per stage (epochs, clock model, measurements, solver, track) with
default parameters; :mod:`registry` names them, :mod:`config` reads variants, and the
``tdoa_*`` and ``twr`` modules run them over a log's tables. Imports the pure stages only.
"""
