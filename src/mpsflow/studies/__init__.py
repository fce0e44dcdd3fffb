"""Reproducible studies behind docs/ (run by `make validate`)."""
