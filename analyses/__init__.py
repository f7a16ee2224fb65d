"""Metrics, accuracy tables and regression comparisons over replays.
"""
