"""Ensembles of registered members: building them from pools, scoring, the paper's tables.

The aggregators themselves are plugins in ``lit_safety.aggregators``.
"""
