"""Computation for signing a design off, each function returning a result object: closed-loop
simulation, operating points, frozen-point margins, Monte-Carlo statistics and the schedule's
export data. Figures and files are in :mod:`ctpg.reporting`.
"""
