"""Scenario files and reference results; this file makes the folder the package robofmu._shipped.scenarios."""
