"""Readers of outside formats (routes, forecasts), one module per format.

Each reader returns the strategist's own objects and reports a bad file as an
:class:`~strategist.errors.InputError` naming the file, the row or field, and what was
expected.
"""
