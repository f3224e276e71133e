"""Serving studies (issue #33): the re-export of the default's graphs."""
