"""Clock models: map an anchor's local time of a reception to the sync node's time base
(two-SYNC, Kalman, RTS, Bitcraze LPS); :mod:`registry` names them.

Pure: imports :mod:`workbench.model`, numpy, scipy and filterpy only.
"""
