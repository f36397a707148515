"""What a user writes: the problem (eq. (8)), its scenarios, signal names, policies and controller structures.

The bottom layer: it imports nothing else of ctpg.
"""
