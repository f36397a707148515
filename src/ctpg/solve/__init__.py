"""One scenario and the ensemble: the forward solve, the costate and its backward solves
(Algorithm 1), the gradient methods, the vmapped ensemble, the multi-process runtime and
linearisation at frozen points. Uses :mod:`ctpg.model` only.
"""
