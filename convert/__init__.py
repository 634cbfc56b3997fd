"""Batch conversion of many scans, on this machine or on a Ray cluster: ``scan2cad batch``."""
