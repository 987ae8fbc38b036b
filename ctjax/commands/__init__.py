"""Thin command-line verbs: each parses its arguments and calls the library."""
