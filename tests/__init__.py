"""Chorus tests (a package so shared fixture plugins such as tests.service_fixtures import)."""
