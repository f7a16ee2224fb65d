"""Serial gateways -> MCAP (``uwb-record``): the only package that opens serial ports.

Imports pyserial, :mod:`workbench.model`, :mod:`workbench.gateway` and :mod:`workbench.logformat`.
"""
