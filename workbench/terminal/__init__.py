"""What the command lines share: :func:`guard.guarded` maps known errors to one line and an
exit status and prints library warnings as ``warning: ...``; :func:`guard.exit_status_help`
lists a command's exit statuses in its ``--help``. Imports :mod:`workbench.model`.
"""
