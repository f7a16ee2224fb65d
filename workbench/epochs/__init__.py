"""Radio events -> epochs: a RANGE frame's receptions with the SYNCs around them (TDoA), the
40-bit unwrap, the receive-power correction, and POLL/RESP/FINAL exchanges and range epochs
(TWR). Pure: imports :mod:`workbench.model`, :mod:`workbench.clocks`, numpy and pandas.
"""
