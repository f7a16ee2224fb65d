"""The uwb-workbench MCAP log format, version 1 (docs/log-format.md): write, read, recover,
and ``uwb-log``. The only package that opens MCAP files; its ``_``-modules are private.

Imports :mod:`workbench.model`, :mod:`workbench.gateway`, mcap, numpy, pandas and pyarrow.
"""
