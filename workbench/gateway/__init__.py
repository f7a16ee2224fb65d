"""Gateway bytes -> lines -> radio events: line framing, the line codec (PROTOCOL.md), the bulk
parser into columns, and per-gateway ingest with sequence tracking and statistics.

Pure: imports :mod:`workbench.model` and numpy only (no MCAP, serial or Rerun).
"""
