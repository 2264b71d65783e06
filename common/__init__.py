"""Plumbing every layer shares and none owns: atomic file writes, background thread priority.

It imports nothing of the project, and anything may import it.
"""
