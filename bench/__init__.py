"""Benchmarks: commands that measure speed, memory and accuracy and write a report."""
