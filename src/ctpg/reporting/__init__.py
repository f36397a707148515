"""Figures, markdown reports and CSV/JSON tables made from the result objects of the layers below."""
