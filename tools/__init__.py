"""Offline tools of rigd (data set generation, detector training); not part of the daemon."""
