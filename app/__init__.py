"""CLEAR Study web layer and command-line interface."""
