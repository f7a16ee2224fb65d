"""Other systems' recordings -> uwb-workbench logs (``uwb-import``): the Crazyflie uSD TDoA
log and the labyrinth TWR dataset. They enter at the measurement layer.

Imports :mod:`workbench.model` and :mod:`workbench.logformat`.
"""
