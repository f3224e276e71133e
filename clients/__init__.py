"""Chorus clients package."""
