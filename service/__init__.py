"""Chorus service package."""
