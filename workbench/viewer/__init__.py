"""The Rerun output: anchors, hyperbolae, covariance ellipses, clock-skew traces, fixes and
errors, the blueprint, and the floor-plan geometry as numpy. The only package that imports
rerun; it may import every stage below it.
"""
