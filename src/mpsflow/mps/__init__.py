"""Moving Particle Semi-implicit method (Koshizuka & Oka 1996) as written in the seed.

``operators`` holds the discrete models (weight, number density, eq 18, eq 19),
``ppe`` the pressure Poisson equation (eq 41) and its solver, ``solver`` the
semi-implicit step (eqs 23-27).
"""
