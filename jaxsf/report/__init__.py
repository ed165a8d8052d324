"""Reporting: the claims, tables and figures of a sweep."""
