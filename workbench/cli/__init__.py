"""The command lines, one module per command (``uwb-replay`` is :mod:`replay`), and
:mod:`guard`, what they share: known errors -> one line and an exit status.

A command parses its arguments, calls library functions and prints; it imports heavy
modules inside the functions that use them, so ``--help`` answers at once. Nothing
below this package imports it.
"""
