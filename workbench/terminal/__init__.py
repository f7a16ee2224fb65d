"""What the command lines share: :func:`guard.guarded` maps known errors to one line and an
exit status and prints library warnings as ``warning: ...``. Imports :mod:`workbench.model`.
"""
