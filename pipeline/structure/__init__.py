"""Structure models: closed forms for a simply supported span and a Hermite FE beam.

All functions take SI units: lengths in m, forces in N, EI in N m², masses in kg/m.
"""
