"""A method over a log -> an estimates table (:func:`run.replay`), and ``uwb-replay``.

Imports :mod:`workbench.pipelines`; only :mod:`cli` touches the log format and the viewer.
"""
