"""Other systems' recordings -> uwb-workbench logs (``uwb-import``, docs/importing.md): Crazyflie
uSD event logs (TDoA2 or TDoA3), the UTIL dataset's CSV and the labyrinth TWR dataset. They
enter at the measurement layer.

Imports :mod:`workbench.model` and :mod:`workbench.logformat`.
"""
